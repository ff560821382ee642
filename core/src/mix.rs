//! Mixing: how many items of each batch come from offline data. With a
//! constant ratio r and batch size B, batch k takes exactly
//! `round(r·B·(k+1)) - round(r·B·k)` offline items, computed in exact
//! rational arithmetic: every batch gets `floor(r·B)` or `ceil(r·B)`, and
//! after any number of batches the offline total is within half an item of
//! `r·B·k`.

use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::fmt;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum MixError {
    #[error("ratio {0}: must be a number in [0, 1] or a fraction p/q with 0 <= p <= q")]
    BadRatio(String),
}

/// The offline share of items, as an exact fraction `num/den`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "RatioRepr", into = "RatioRepr")]
pub struct Ratio {
    num: u64,
    den: u64,
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum RatioRepr {
    Float(f64),
    Text(String),
}

impl TryFrom<RatioRepr> for Ratio {
    type Error = MixError;
    fn try_from(r: RatioRepr) -> Result<Ratio, MixError> {
        match r {
            RatioRepr::Float(x) => Ratio::from_f64(x),
            RatioRepr::Text(t) => t.parse(),
        }
    }
}

impl From<Ratio> for RatioRepr {
    fn from(r: Ratio) -> RatioRepr {
        RatioRepr::Text(r.to_string())
    }
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

impl Ratio {
    pub const HALF: Ratio = Ratio { num: 1, den: 2 };
    pub const ZERO: Ratio = Ratio { num: 0, den: 1 };
    pub const ONE: Ratio = Ratio { num: 1, den: 1 };

    pub fn new(num: u64, den: u64) -> Result<Ratio, MixError> {
        if den == 0 || num > den || den > 1 << 40 {
            return Err(MixError::BadRatio(format!("{num}/{den}")));
        }
        let g = gcd(num, den).max(1);
        Ok(Ratio { num: num / g, den: den / g })
    }

    /// The closest fraction with denominator at most 10^6 (continued
    /// fractions): 0.7 is 7/10, 1.0/3.0 is 1/3.
    pub fn from_f64(x: f64) -> Result<Ratio, MixError> {
        if !(x.is_finite() && (0.0..=1.0).contains(&x)) {
            return Err(MixError::BadRatio(x.to_string()));
        }
        const MAX_DEN: u64 = 1_000_000;
        let (mut p0, mut q0, mut p1, mut q1) = (0u64, 1u64, 1u64, 0u64);
        let mut v = x;
        for _ in 0..64 {
            let a = v.floor();
            let ai = a as u64;
            let (p2, q2) = (
                ai.saturating_mul(p1).saturating_add(p0),
                ai.saturating_mul(q1).saturating_add(q0),
            );
            if q2 > MAX_DEN {
                break;
            }
            (p0, q0, p1, q1) = (p1, q1, p2, q2);
            let frac = v - a;
            if frac < 1e-12 || (p1 as f64 / q1 as f64 - x).abs() < 1e-15 {
                break;
            }
            v = 1.0 / frac;
        }
        Ratio::new(p1, q1)
    }

    pub fn num(self) -> u64 {
        self.num
    }
    pub fn den(self) -> u64 {
        self.den
    }
    pub fn as_f64(self) -> f64 {
        self.num as f64 / self.den as f64
    }

    /// `round(self · items)`, halves rounded up, exactly.
    pub(crate) fn round_mul(self, items: u128) -> u128 {
        (2 * u128::from(self.num) * items + u128::from(self.den)) / (2 * u128::from(self.den))
    }
}

impl fmt::Display for Ratio {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.num, self.den)
    }
}

impl std::str::FromStr for Ratio {
    type Err = MixError;
    fn from_str(s: &str) -> Result<Ratio, MixError> {
        let bad = || MixError::BadRatio(s.to_string());
        match s.split_once('/') {
            Some((a, b)) => Ratio::new(
                a.trim().parse().map_err(|_| bad())?,
                b.trim().parse().map_err(|_| bad())?,
            ),
            None => Ratio::from_f64(s.trim().parse().map_err(|_| bad())?),
        }
    }
}

/// How the offline share evolves over a stream's batches.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "schedule", rename_all = "snake_case", deny_unknown_fields)]
pub enum Schedule {
    /// RaE: the same offline share in every batch (default 1/2).
    Constant { ratio: Ratio },
    /// The AWAC-style baseline: offline data only for the first
    /// `offline_batches` batches, then offline and online data as one
    /// shared pool, each item drawn uniformly from the union.
    OfflineThenShared { offline_batches: u64 },
    /// Online data only (training from scratch).
    OnlineOnly,
    /// Offline data only (offline RL).
    OfflineOnly,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule::Constant { ratio: Ratio::HALF }
    }
}

impl Schedule {
    /// Whether the schedule ever needs offline / online data.
    pub fn uses_offline(&self) -> bool {
        !matches!(self, Schedule::OnlineOnly)
            && !matches!(self, Schedule::Constant { ratio } if ratio.num == 0)
    }
    pub fn uses_online(&self) -> bool {
        !matches!(self, Schedule::OfflineOnly)
            && !matches!(self, Schedule::Constant { ratio } if ratio.num == ratio.den)
    }
}

/// Decides the offline quota of each batch.
#[derive(Clone, Debug)]
pub struct Mixer {
    schedule: Schedule,
    batches: u64,
    /// Offline items handed out so far under a constant ratio.
    offline_total: u128,
    /// Items handed out so far under a constant ratio.
    items_total: u128,
}

impl Mixer {
    pub fn new(schedule: Schedule) -> Mixer {
        Mixer { schedule, batches: 0, offline_total: 0, items_total: 0 }
    }

    pub fn schedule(&self) -> Schedule {
        self.schedule
    }

    /// Whether the next batch is offline data only (offline RL, a ratio of
    /// 1, or the offline phase of `OfflineThenShared`): it needs nothing
    /// from the online ring, so rate limits on online data do not apply.
    pub fn next_is_offline_only(&self) -> bool {
        match self.schedule {
            Schedule::OfflineOnly => true,
            Schedule::Constant { ratio } => ratio.num == ratio.den,
            Schedule::OfflineThenShared { offline_batches } => self.batches < offline_batches,
            Schedule::OnlineOnly => false,
        }
    }

    /// Batches decided so far.
    pub fn batches(&self) -> u64 {
        self.batches
    }

    /// Offline items of the next batch of `b` items. For the shared-pool
    /// phase, `pool` gives the (offline, online) item counts to draw from
    /// and `rng` draws each item's side.
    pub(crate) fn next_quota(&mut self, b: usize, pool: (u64, u64), rng: &mut Rng) -> usize {
        let q = match self.schedule {
            Schedule::Constant { ratio } => {
                self.items_total += b as u128;
                let target = ratio.round_mul(self.items_total);
                let q = (target - self.offline_total) as usize;
                self.offline_total = target;
                q
            }
            Schedule::OfflineOnly => b,
            Schedule::OnlineOnly => 0,
            Schedule::OfflineThenShared { offline_batches } => {
                if self.batches < offline_batches {
                    b
                } else {
                    let total = pool.0.saturating_add(pool.1);
                    if total == 0 {
                        0
                    } else {
                        (0..b).filter(|_| rng.below(total) < pool.0).count()
                    }
                }
            }
        };
        self.batches += 1;
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use proptest::prelude::{prop_assert, prop_assume, prop_oneof, proptest, Just};

    #[test]
    fn ratios_parse_exactly() {
        assert_eq!(Ratio::from_f64(0.7).unwrap(), Ratio::new(7, 10).unwrap());
        assert_eq!(Ratio::from_f64(1.0 / 3.0).unwrap(), Ratio::new(1, 3).unwrap());
        assert_eq!("1/3".parse::<Ratio>().unwrap(), Ratio::new(2, 6).unwrap());
        assert_eq!("0.5".parse::<Ratio>().unwrap(), Ratio::HALF);
        assert_eq!(Ratio::from_f64(0.0).unwrap(), Ratio::ZERO);
        assert_eq!(Ratio::from_f64(1.0).unwrap(), Ratio::ONE);
        assert!(Ratio::from_f64(1.5).is_err());
        assert!("3/2".parse::<Ratio>().is_err());
        assert!(Ratio::from_f64(f64::NAN).is_err());
    }

    fn check_quota(ratio: Ratio, b: usize, batches: usize) {
        let mut m = Mixer::new(Schedule::Constant { ratio });
        let mut rng = Rng::new(0);
        let (num, den) = (u128::from(ratio.num()), u128::from(ratio.den()));
        let lo = (num * b as u128 / den) as usize;
        let hi = (num * b as u128).div_ceil(den) as usize;
        let mut total = 0u128;
        for k in 1..=batches {
            let q = m.next_quota(b, (0, 0), &mut rng);
            assert!(q == lo || q == hi, "batch {k}: {q} not in {{{lo}, {hi}}}");
            assert!(q <= b);
            total += q as u128;
            // |total - r·B·k| <= 1/2, i.e. |2·den·total - 2·num·B·k| <= den.
            let exact = 2 * num * (b * k) as u128;
            let got = 2 * den * total;
            assert!(got.abs_diff(exact) <= den, "after {k} batches: {total} offline items");
        }
    }

    #[test]
    fn quota_for_named_ratios() {
        for r in ["0", "0.5", "0.7", "1/3", "1"] {
            for b in [1, 2, 3, 7, 255, 256] {
                check_quota(r.parse().unwrap(), b, 500);
            }
        }
        let mut m = Mixer::new(Schedule::Constant { ratio: Ratio::HALF });
        let mut rng = Rng::new(0);
        assert_eq!(m.next_quota(256, (0, 0), &mut rng), 128);
    }

    proptest! {
        #[test]
        fn quota_is_exact(r in prop_oneof![Just(0.0), Just(0.5), Just(0.7), Just(1.0 / 3.0), Just(1.0), 0.0f64..=1.0],
                          b in 1usize..1024, batches in 1usize..300) {
            check_quota(Ratio::from_f64(r).unwrap(), b, batches);
        }

        #[test]
        fn quota_with_varying_batch_sizes(num in 0u64..=50, den in 1u64..=50, sizes in proptest::collection::vec(1usize..300, 1..100)) {
            prop_assume!(num <= den);
            let ratio = Ratio::new(num, den).unwrap();
            let mut m = Mixer::new(Schedule::Constant { ratio });
            let mut rng = Rng::new(0);
            let (mut total, mut items) = (0u128, 0u128);
            for b in sizes {
                total += m.next_quota(b, (0, 0), &mut rng) as u128;
                items += b as u128;
                prop_assert!((2 * u128::from(ratio.den()) * total).abs_diff(2 * u128::from(ratio.num()) * items) <= u128::from(ratio.den()));
            }
        }
    }

    #[test]
    fn schedules() {
        let mut rng = Rng::new(1);
        let mut m = Mixer::new(Schedule::OfflineThenShared { offline_batches: 2 });
        assert_eq!(m.next_quota(10, (5, 5), &mut rng), 10);
        assert_eq!(m.next_quota(10, (5, 5), &mut rng), 10);
        let shared: usize = (0..1000).map(|_| m.next_quota(100, (300, 100), &mut rng)).sum();
        let share = shared as f64 / 100_000.0;
        assert!((share - 0.75).abs() < 0.01, "{share}");
        assert_eq!(m.next_quota(10, (0, 7), &mut rng), 0);
        assert_eq!(Mixer::new(Schedule::OnlineOnly).next_quota(10, (1, 1), &mut rng), 0);
        assert_eq!(Mixer::new(Schedule::OfflineOnly).next_quota(10, (1, 1), &mut rng), 10);
        assert!(!Schedule::OnlineOnly.uses_offline());
        assert!(!Schedule::Constant { ratio: Ratio::ONE }.uses_online());
    }
}
