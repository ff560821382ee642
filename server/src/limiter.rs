//! The rate limiter of one experiment, in Reverb's terms: a minimum ring
//! size before sampling, a samples-per-insert ratio with an error buffer
//! (whichever side runs ahead waits), and a lockstep mode in which batch k
//! is served exactly when `min + ceil(k·B / spi)` steps are in, with ingest
//! paused there until it is, so the stream is reproducible.
//!
//! Ingest and the streams share it (behind the experiment's lock): ingest
//! sets `inserted` and asks `insert_allowance`; a stream asks `may_sample`
//! before it plans a batch, counts it with `sampled` when planned and with
//! `gathered` once its items are written. In lockstep, ingest waits until
//! every planned batch is gathered, so the items of a batch are drawn from
//! a ring that does not move while they are.

use raed_client::ipc::control::RateLimits;

#[derive(Clone, Debug)]
pub struct Limiter {
    pub limits: RateLimits,
    /// Whether batches need online items (else the minimum size is moot).
    pub needs_online: bool,
    /// Steps inserted into the ring.
    pub inserted: u64,
    /// Items sampled, over all streams.
    pub sampled: u64,
    pub offline_items: u64,
    pub online_items: u64,
    pub batches: u64,
    /// Batches that held online items (lockstep counts these), planned.
    pub paced_batches: u64,
    /// Of those, the ones whose items are all written.
    pub paced_done: u64,
    /// The batch size lockstep paces ingest by (the first stream's).
    pub batch: u64,
}

/// Checks rate limits when an experiment is created: values that would
/// overflow, never let anything through, or deadlock are refused.
pub fn validate(l: &RateLimits) -> Result<(), String> {
    if !(l.error_buffer.is_finite() && l.error_buffer >= 0.0) {
        return Err(format!("error_buffer {} must be finite and >= 0", l.error_buffer));
    }
    if let Some(spi) = l.samples_per_insert {
        if !(spi.is_finite() && (1e-3..=1e6).contains(&spi)) {
            return Err(format!("samples_per_insert {spi} must be in [0.001, 1e6]"));
        }
    } else if l.lockstep {
        return Err("lockstep needs samples_per_insert".into());
    }
    if l.min_size_to_sample > 1 << 48 {
        return Err(format!("min_size_to_sample {} is beyond any ring", l.min_size_to_sample));
    }
    if l.max_wait_ms == 0 || l.max_wait_ms > 3_600_000 {
        return Err(format!("max_wait_ms {} must be in 1..=3600000", l.max_wait_ms));
    }
    Ok(())
}

/// Checks a stream against its experiment's limits: outside lockstep, the
/// error buffer must cover one batch plus one chunk of inserts, or sampling
/// and inserting could each wait for the other forever.
pub fn validate_stream(l: &RateLimits, batch: u64, chunk_steps: u64) -> Result<(), String> {
    if let (Some(spi), false) = (l.samples_per_insert, l.lockstep) {
        let need = batch as f64 + spi * chunk_steps as f64;
        if l.error_buffer < need {
            return Err(format!(
                "error_buffer {} is too small for batches of {batch} at \
                samples_per_insert {spi} with chunks of {chunk_steps} steps (needs >= {need})",
                l.error_buffer
            ));
        }
    }
    Ok(())
}

impl Limiter {
    pub fn new(limits: RateLimits, needs_online: bool) -> Limiter {
        Limiter {
            limits,
            needs_online,
            inserted: 0,
            sampled: 0,
            offline_items: 0,
            online_items: 0,
            batches: 0,
            paced_batches: 0,
            paced_done: 0,
            batch: 0,
        }
    }

    fn spi(&self) -> Option<f64> {
        self.limits.samples_per_insert.filter(|s| s.is_finite() && *s > 0.0)
    }

    /// Steps that must be in before paced batch `k` of `b` items in lockstep.
    fn lockstep_target(&self, k: u64, b: u64) -> Option<u64> {
        let spi = self.spi()?;
        let ahead = (k.saturating_mul(b) as f64 / spi).ceil() as u64;
        self.limits.lockstep.then(|| self.limits.min_size_to_sample.saturating_add(ahead))
    }

    /// Whether a batch of `b` items may be sampled now, or why it waits.
    /// A batch of offline items only (offline RL, or AWAC's offline
    /// phase before any online data) never waits: the limits pace
    /// sampling to the online data.
    pub fn may_sample(&self, b: u64, offline_only: bool) -> Result<(), String> {
        if offline_only {
            return Ok(());
        }
        let min = self.limits.min_size_to_sample;
        if self.needs_online && self.inserted < min {
            return Err(format!(
                "the ring holds {} steps; min_size_to_sample is {min}",
                self.inserted
            ));
        }
        if let Some(target) = self.lockstep_target(self.paced_batches, b) {
            if self.inserted < target {
                return Err(format!(
                    "lockstep: batch {} is served at {target} inserted steps, {} are in",
                    self.paced_batches, self.inserted
                ));
            }
            return Ok(());
        }
        if let Some(spi) = self.spi() {
            let allowed = spi * self.inserted.saturating_sub(min) as f64 + self.limits.error_buffer;
            if (self.sampled + b) as f64 > allowed {
                return Err(format!(
                    "samples per insert {spi}: {} items sampled for {} steps inserted (error \
                        buffer {}): sampling waits for inserts",
                    self.sampled, self.inserted, self.limits.error_buffer
                ));
            }
        }
        Ok(())
    }

    /// Steps the ingest may take now (None: no limit). In lockstep none
    /// while a planned batch is still being gathered (every planned batch's
    /// target is at or below `inserted`), then up to the next target.
    pub fn insert_allowance(&self) -> Option<u64> {
        if let Some(target) = self.lockstep_target(self.paced_done, self.batch) {
            return Some(target.saturating_sub(self.inserted));
        }
        let spi = self.spi()?;
        let cap = (((self.sampled as f64 + self.limits.error_buffer) / spi).floor() as u64)
            .saturating_add(self.limits.min_size_to_sample);
        Some(cap.saturating_sub(self.inserted))
    }

    /// Counts a batch whose items are all written (`offline_only` as it was
    /// planned).
    pub fn gathered(&mut self, offline_only: bool) {
        if !offline_only {
            self.paced_done += 1;
        }
    }

    /// Counts a planned batch; offline-only batches do not count toward
    /// samples per insert.
    pub fn sampled(&mut self, b: u64, offline: u64, online: u64, offline_only: bool) {
        if !offline_only {
            self.sampled += b;
            self.paced_batches += 1;
        }
        self.offline_items += offline;
        self.online_items += online;
        self.batches += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimum_size_and_ratio() {
        let mut l = Limiter::new(
            RateLimits {
                min_size_to_sample: 100,
                samples_per_insert: Some(2.0),
                error_buffer: 64.0,
                ..RateLimits::default()
            },
            true,
        );
        l.inserted = 50;
        assert!(l.may_sample(32, false).unwrap_err().contains("min_size_to_sample"));
        l.inserted = 100;
        l.may_sample(32, false).unwrap(); // 32 <= 0*2 + 64
        l.sampled(32, 16, 16, false);
        l.sampled(32, 16, 16, false);
        assert!(l.may_sample(32, false).unwrap_err().contains("samples per insert"));
        l.inserted = 116; // 16 more steps allow 32 more items
        l.may_sample(32, false).unwrap();
        // Inserts wait when sampling lags: 64 sampled + 64 buffer = 128 items = 64 steps past min.
        assert_eq!(l.insert_allowance(), Some(164 - 116));
    }

    #[test]
    fn hostile_limits_are_refused_not_overflowed() {
        let mut l = RateLimits { samples_per_insert: Some(1e-14), ..RateLimits::default() };
        assert!(validate(&l).is_err());
        l.samples_per_insert = Some(1.0);
        l.error_buffer = f64::NAN;
        assert!(validate(&l).is_err());
        l.error_buffer = 10.0;
        assert!(validate(&l).is_ok());
        assert!(validate_stream(&l, 32, 16).is_err(), "a buffer below one batch deadlocks");
        l.error_buffer = 64.0;
        assert!(validate_stream(&l, 32, 16).is_ok());
        assert!(validate(&RateLimits { lockstep: true, ..RateLimits::default() }).is_err());
        // Even unvalidated extremes saturate instead of panicking.
        let x = Limiter::new(
            RateLimits {
                samples_per_insert: Some(1e-300),
                min_size_to_sample: u64::MAX,
                ..RateLimits::default()
            },
            true,
        );
        let _ = x.insert_allowance();
        let _ = x.may_sample(8, false);
    }

    #[test]
    fn lockstep_targets() {
        let mut l = Limiter::new(
            RateLimits {
                min_size_to_sample: 10,
                samples_per_insert: Some(4.0),
                lockstep: true,
                ..RateLimits::default()
            },
            true,
        );
        l.batch = 8;
        assert_eq!(l.insert_allowance(), Some(10));
        l.inserted = 10;
        l.may_sample(8, false).unwrap();
        assert_eq!(l.insert_allowance(), Some(0));
        l.sampled(8, 4, 4, false);
        // Planned, not yet gathered: ingest still waits.
        assert_eq!(l.insert_allowance(), Some(0));
        l.gathered(false);
        assert_eq!(l.insert_allowance(), Some(2)); // batch 1 at 10 + ceil(8/4)
        assert!(l.may_sample(8, false).is_err());
        l.inserted = 12;
        l.may_sample(8, false).unwrap();
    }
}
