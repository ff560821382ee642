//! The control service: create, close and list experiments, open and close
//! batch streams, ask for status. Small JSON messages over iceoryx2
//! request/response (this is not the hot path).

use super::{ipc_err, names, service_name, IpcError, Svc};
use crate::batch::BatchLayout;
use crate::mix::Schedule;
use crate::remote::{keys, zerr, Endpoint, Link};
use crate::sampler::SamplerConfig;
use crate::schema::Schema;
use crate::select::Selection;
use crate::status::DaemonStatus;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use raed_core::archive::SealInfo;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Reverb-style rate limits of an experiment's streams.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RateLimits {
    /// Steps the ring must hold before any batch with online items is served.
    #[serde(default = "default_min_size")]
    pub min_size_to_sample: u64,
    /// Items sampled (all streams, offline and online) per step inserted;
    /// None: no limit.
    #[serde(default, serialize_with = "finite::option")]
    pub samples_per_insert: Option<f64>,
    /// How far (in items) sampling may run ahead of or behind
    /// `samples_per_insert` before the faster side waits.
    #[serde(default = "default_error_buffer", serialize_with = "finite::value")]
    pub error_buffer: f64,
    /// Lockstep: batch k is served exactly when `min_size_to_sample +
    /// ceil(k·B / samples_per_insert)` steps have been inserted, and ingest
    /// pauses there until it is. With one actor (or a fixed actor
    /// schedule) the whole batch stream is reproducible.
    #[serde(default)]
    pub lockstep: bool,
    /// Longest a batch request waits for the limiter before it is answered
    /// with an error saying why, in milliseconds.
    #[serde(default = "default_wait_ms")]
    pub max_wait_ms: u64,
}

/// Floats that JSON cannot carry are refused when a request is encoded:
/// serde_json writes NaN and infinities as `null`, which for an optional
/// limit reads back as "no limit".
mod finite {
    use serde::{ser::Error, Serializer};

    pub(super) fn value<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if !v.is_finite() {
            return Err(S::Error::custom(format!("{v} is not a finite number")));
        }
        s.serialize_f64(*v)
    }

    pub(super) fn option<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(x) => value(x, s),
            None => s.serialize_none(),
        }
    }
}

fn default_min_size() -> u64 {
    1
}
fn default_error_buffer() -> f64 {
    1e6
}
fn default_wait_ms() -> u64 {
    10_000
}

impl Default for RateLimits {
    fn default() -> Self {
        RateLimits {
            min_size_to_sample: 1,
            samples_per_insert: None,
            error_buffer: default_error_buffer(),
            lockstep: false,
            max_wait_ms: default_wait_ms(),
        }
    }
}

/// What an experiment is, as a client creates it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    pub name: String,
    #[serde(default)]
    pub task: String,
    #[serde(default)]
    pub algorithm: String,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub tags: Vec<String>,
    pub schema: Schema,
    /// Steps the online ring holds.
    #[serde(default = "default_ring")]
    pub ring_capacity: u64,
    /// Offline data (empty: none).
    #[serde(default)]
    pub selection: Selection,
    #[serde(default)]
    pub schedule: Schedule,
    #[serde(default)]
    pub rate: RateLimits,
    /// Steps per ingest chunk (actors' writers loan chunks this large).
    #[serde(default = "default_chunk")]
    pub chunk_steps: u32,
    /// Edits of the task's model parameters its actors run with
    /// (`rae-actor --model-set`, e.g. `body_mass:left_foot=+0.5`), recorded
    /// in the archive's metadata. The daemon records them and checks
    /// nothing of them: the actors apply them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub model_edits: Vec<String>,
    /// Control steps its actors hold each action for (`rae-actor
    /// --action-repeat`), recorded in the archive's metadata like
    /// `model_edits`; 1 (the task's own control step) is left out.
    #[serde(
        default = "raed_core::archive::default_action_repeat",
        skip_serializing_if = "raed_core::archive::is_default_action_repeat"
    )]
    pub action_repeat: u32,
}

fn default_ring() -> u64 {
    100_000
}
fn default_chunk() -> u32 {
    32
}

/// A batch stream request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamSpec {
    pub experiment: String,
    /// Batch size, item kind, seed (the schedule is the experiment's).
    pub sampler: SamplerConfig,
    /// Batches kept in flight (requested ahead of use).
    #[serde(default = "default_prefetch")]
    pub prefetch: u32,
    /// Restore the stream's priorities from this file (absolute; written by
    /// `SavePriorities` for a stream of the same selection) before its
    /// first batch. A damaged or foreign file refuses the stream.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub priorities: Option<std::path::PathBuf>,
    /// Batches each of the stream's request slots may lend at once
    /// (default [`DEFAULT_HELD`], at most [`MAX_HELD`]): a learner holding
    /// batches in the order it received them may hold
    /// [`StreamSpec::lendable`] of them; every batch it holds stays in the
    /// daemon's shared memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held: Option<u32>,
}

/// Batches a request slot of a stream lends at once by default.
pub const DEFAULT_HELD: u32 = 2;
/// The most a stream may ask for.
pub const MAX_HELD: u32 = 64;

impl StreamSpec {
    /// A stream of `experiment`'s batches as `sampler` draws them, with
    /// the default prefetch (2) and held batches, no priorities restored.
    pub fn new(experiment: impl Into<String>, sampler: SamplerConfig) -> StreamSpec {
        StreamSpec {
            experiment: experiment.into(),
            sampler,
            prefetch: default_prefetch(),
            priorities: None,
            held: None,
        }
    }

    /// The stream's request slots: iceoryx2 gives a client of `prefetch`
    /// requests in flight 2·(prefetch + 1), reused in turn.
    pub fn slots(&self) -> u32 {
        2 * (self.prefetch.clamp(1, 16) + 1)
    }
    /// Batches per slot.
    pub fn held_per_slot(&self) -> u32 {
        self.held.unwrap_or(DEFAULT_HELD).clamp(1, MAX_HELD)
    }
    /// The batches a learner holding them in the order received may hold
    /// at once (fewer when those it keeps came through the same slot).
    pub fn lendable(&self) -> u32 {
        self.slots() * self.held_per_slot()
    }
}

fn default_prefetch() -> u32 {
    2
}

/// Control requests.
// One is built per call and serialised at once, never stored in bulk: the
// size of the experiment variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum ControlRequest {
    CreateExperiment(ExperimentSpec),
    CloseExperiment {
        name: String,
    },
    /// What an actor needs to publish: the schema and chunk size.
    OpenWriter {
        experiment: String,
        /// The writer's id, sent by remote writers only (absent from a
        /// local writer's request, whose bytes stay as they were): the
        /// daemon's gateway relays chunks only of writers that opened
        /// through it, so that a writer that has not yet seen a restarted
        /// daemon cannot hand it the middle of an episode.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        actor: Option<u64>,
        /// The sequence number of the first chunk the writer sends through
        /// this opening (remote writers only): the gateway drops chunks of
        /// the writer's earlier openings that Zenoh delivers after it (put
        /// to a daemon that died, still queued), which would otherwise
        /// hand the new daemon an episode twice, or its middle.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        seq: Option<u64>,
    },
    OpenStream(StreamSpec),
    CloseStream {
        id: u64,
    },
    /// Write a stream's priority state (sum trees, FIFO/LIFO queues) to
    /// `path` (absolute, written atomically, owner-only); answers its bytes.
    SavePriorities {
        stream: u64,
        path: std::path::PathBuf,
    },
    ListExperiments,
    ListArchives,
    Status,
    /// The root's lineage, as the live page shows it ([`LineageAnswer`]).
    Lineage,
    /// The studies `raed run` runs on the root, the newest first
    /// (`Vec<StudyProgress>`, as the live page shows them).
    Studies,
    /// Answered once the daemon has taken every chunk of `actor` up to
    /// sequence number `seq` (a writer's flush barrier before it exits).
    Barrier {
        experiment: String,
        actor: u64,
        seq: u64,
        /// Fail if episodes of this writer were lost (a `sync` or `close`);
        /// false for the writer's flow-control probes, which must not take
        /// the report from the `sync` it is owed to.
        #[serde(default = "yes", skip_serializing_if = "is_true")]
        losses: bool,
    },
    /// Stop the daemon cleanly (as SIGTERM does).
    Shutdown,
}

/// The answer to `OpenWriter`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WriterInfo {
    pub schema: Schema,
    pub chunk_steps: u32,
    pub service: String,
    pub rejects: String,
}

/// The answer to `OpenStream`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamInfo {
    pub id: u64,
    pub service: String,
    pub layout: BatchLayout,
    pub schema: Schema,
    /// The offline archives' ids in the order of the batches' `source`
    /// tags (`source` k+1 is `archives[k]`).
    #[serde(default)]
    pub archives: Vec<String>,
    /// What restoring `StreamSpec::priorities` did, when asked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub priorities_restored: Option<raed_core::sampler::RestoreReport>,
}

/// How every answer travels: `{"ok": ANSWER}` or `{"error": MESSAGE}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Envelope {
    Ok(serde_json::Value),
    Error(String),
}

/// The answer to `CreateExperiment`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Created {
    pub name: String,
    /// The new archive's id.
    pub archive: String,
    /// The online ring's file.
    pub ring: String,
    /// The archives the selection left out, each with why: those chosen
    /// that cannot be opened (damaged), those whose metadata cannot be
    /// read. A selection serves from the rest.
    #[serde(default)]
    pub skipped: Vec<String>,
}

/// The answer to `CloseExperiment`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Closed {
    pub archive: String,
    pub seal: SealInfo,
    /// Episodes the archive could not take during the experiment (a full
    /// disk): every one of them failed its writer's flush barrier.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub episodes_lost: u64,
    /// This name was closed before: the answer is that close's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub already_closed: bool,
}

fn yes() -> bool {
    true
}

fn is_true(b: &bool) -> bool {
    *b
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// The answer to `CloseStream`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamClosed {
    pub closed: u64,
}

/// The answer to `SavePriorities`: the bytes written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrioritiesSaved {
    pub bytes: u64,
}

/// The answer to `Barrier`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BarrierPassed {
    /// The last sequence number taken from the actor, if any.
    pub taken: Option<u64>,
    /// The chunks are taken but their episodes are not all archived yet
    /// (the barrier gave up waiting for the archive).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub pending: bool,
}

/// The answer to `Lineage`: the root's archives and replays
/// (`raed_client::lineage::Lineage` as JSON), and the same drawn as SVG,
/// each archive linked to `#archive-row-ID`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineageAnswer {
    pub lineage: serde_json::Value,
    pub svg: String,
}

/// The answer to `ListArchives`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArchiveList {
    pub archives: Vec<ArchiveSummary>,
    /// Archives that could not be read, each as its error.
    pub damaged: Vec<String>,
}

/// One archive of `ArchiveList`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArchiveSummary {
    pub id: String,
    /// Its experiment's name.
    pub name: String,
    pub steps: u64,
    pub episodes: u64,
    pub sealed: bool,
}

/// The answer to `Shutdown`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stopping {
    pub stopping: bool,
}

/// A control client of a daemon: the local daemon of a data root
/// (iceoryx2), or a remote one (Zenoh queries on [`keys::control`]; see
/// [`crate::remote`]). The requests and answers are the same JSON either
/// way.
pub struct Control {
    endpoint: Endpoint,
    /// The endpoint as a path, for [`Control::root`] and the errors.
    path: PathBuf,
    link: super::Owned<ControlLink>,
    watch: super::DaemonWatch,
}

enum ControlLink {
    // Dropped before the node (fields drop in order).
    Local { client: Client<Svc, [u8], (), [u8], ()>, _node: Node<Svc> },
    Remote { link: Arc<Link> },
}

/// How long a control call waits for the daemon.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(20);

impl Control {
    /// Connects to the daemon of `root`, or to the remote daemon that
    /// `RAED_CONNECT` names when it is set ([`Endpoint::from_env`]); fails
    /// at once if none runs.
    pub fn connect(root: &Path) -> Result<Control, IpcError> {
        Control::connect_to(&Endpoint::from_env(root)?)
    }

    /// Connects to the daemon at `endpoint` (fails at once if none runs).
    pub fn connect_to(endpoint: &Endpoint) -> Result<Control, IpcError> {
        let link = match endpoint {
            Endpoint::Local(root) => Control::local(root)?,
            Endpoint::Remote(at) => ControlLink::Remote { link: Link::to(at)? },
        };
        Ok(Control {
            endpoint: endpoint.clone(),
            path: endpoint.path(),
            link: super::Owned::new(link),
            watch: super::DaemonWatch::new(endpoint)?,
        })
    }

    fn local(root: &Path) -> Result<ControlLink, IpcError> {
        let node = super::node(root, "raed-control-client")?;
        // A daemon that runs may be making its service again (see the
        // daemon's control tick), or the service may be full of nodes for
        // a moment: those are waited out, briefly.
        let until = Instant::now() + Duration::from_secs(2);
        let svc = loop {
            let e = match node
                .service_builder(&service_name(names::CONTROL)?)
                .request_response::<[u8], [u8]>()
                .open()
            {
                Ok(svc) => break svc,
                Err(e) => e,
            };
            use iceoryx2::service::builder::request_response::RequestResponseOpenError as E;
            let daemon_runs = super::daemon_pid(root).is_some_and(super::process_alive);
            if Instant::now() < until && (daemon_runs || !matches!(e, E::DoesNotExist)) {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            return Err(match e {
                E::DoesNotExist => IpcError::NoDaemon { root: root.to_path_buf() },
                e => IpcError::Ipc(format!("cannot open the daemon's control service: {e:?}")),
            });
        };
        // The daemon serves a bounded number of control clients at once;
        // when all are taken, wait (up to 5 s) for one to be free.
        let mut tries = 0;
        let client = loop {
            match svc
                .client_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
            {
                Ok(c) => break c,
                Err(e) if tries >= 100 => {
                    return Err(IpcError::Ipc(format!("control client: {e:?}")))
                }
                Err(_) => {
                    tries += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        };
        Ok(ControlLink::Local { client, _node: node })
    }

    /// Sends a request; returns the daemon's JSON answer, or its refusal.
    /// A request that only reads (status, lists, a writer's info, a flush
    /// barrier), opens a stream or closes an experiment (the daemon answers
    /// a repeated close as it did the first, with `already_closed`) is sent
    /// again when its answer channel drops while the daemon's service
    /// stands (seen under heavy load and while the daemon cleans up a
    /// killed peer's resources), a few times within CONTROL_TIMEOUT. A
    /// remote one is also sent again once a daemon that was out of sight
    /// (a cut link) is back, within [`super::reconnect_wait`].
    pub fn call(&self, req: &ControlRequest) -> Result<serde_json::Value, IpcError> {
        self.link.check("client")?;
        // (A stream opened twice because its first answer was lost has no
        // client, and the daemon closes it within seconds.)
        let idempotent = matches!(
            req,
            ControlRequest::Status
                | ControlRequest::ListExperiments
                | ControlRequest::ListArchives
                | ControlRequest::Lineage
                | ControlRequest::Studies
                | ControlRequest::OpenWriter { .. }
                | ControlRequest::Barrier { .. }
                | ControlRequest::OpenStream(_)
                | ControlRequest::CloseExperiment { .. }
        );
        let start = Instant::now();
        let mut tries = 0;
        loop {
            let r = match &*self.link {
                ControlLink::Local { client, .. } => self.call_local(client, req),
                ControlLink::Remote { link } => self.call_remote(link, req),
            };
            match r {
                Err(IpcError::NoDaemon { .. })
                    if idempotent && tries < 5 && start.elapsed() < CONTROL_TIMEOUT =>
                {
                    tries += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(IpcError::Unreachable { .. }) if idempotent && self.watch.out_of_sight() => {
                    // Either the same daemon comes back (the call goes
                    // again), another does (DaemonGone), or none in time.
                    self.watch.wait_in_sight(start + super::reconnect_wait())?;
                }
                // Cut short while a daemon is in sight (its predecessor's
                // session closing): a few more tries, then the caller's.
                Err(IpcError::Unreachable { .. }) if idempotent && tries < 5 => {
                    tries += 1;
                    self.watch.check_now()?;
                    std::thread::sleep(Duration::from_millis(100));
                }
                r => return r,
            }
        }
    }

    fn call_local(
        &self,
        client: &Client<Svc, [u8], (), [u8], ()>,
        req: &ControlRequest,
    ) -> Result<serde_json::Value, IpcError> {
        let body = serde_json::to_vec(req).map_err(|e| IpcError::Protocol(e.to_string()))?;
        // A client just created may not be connected to the server yet (a
        // busy daemon connects it on its next turn, and on a saturated
        // machine that turn can take seconds): retry for up to
        // CONTROL_TIMEOUT before concluding that no daemon runs.
        let mut tries = 0;
        let pending = loop {
            let p = client
                .loan_slice_uninit(body.len())
                .map_err(ipc_err("loan"))?
                .write_from_slice(&body)
                .send()
                .map_err(ipc_err("send"))?;
            if p.number_of_server_connections() > 0 {
                break p;
            }
            tries += 1;
            if tries > CONTROL_TIMEOUT.as_millis() / 10 {
                return Err(IpcError::NoDaemon { root: self.path.clone() });
            }
            self.watch.check()?;
            drop(p);
            std::thread::sleep(Duration::from_millis(10));
        };
        let start = Instant::now();
        loop {
            if let Some(resp) = pending.receive().map_err(ipc_err("receive"))? {
                return open_envelope(resp.payload());
            }
            if !pending.is_connected() {
                return Err(IpcError::NoDaemon { root: self.path.clone() });
            }
            if start.elapsed() > CONTROL_TIMEOUT {
                return Err(IpcError::Timeout {
                    what: "the daemon's answer".into(),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            self.watch.check()?;
            std::thread::sleep(Duration::from_micros(50));
        }
    }

    /// One remote call: a query on the daemon's control key, answered by
    /// its gateway with the envelope the daemon gave.
    fn call_remote(
        &self,
        link: &Link,
        req: &ControlRequest,
    ) -> Result<serde_json::Value, IpcError> {
        let body = serde_json::to_vec(req).map_err(|e| IpcError::Protocol(e.to_string()))?;
        self.watch.check_now()?;
        let start = Instant::now();
        let replies = link
            .session()
            .get(keys::control(link.role()))
            .payload(body)
            // One answerer: its reply is handed over as it comes.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(CONTROL_TIMEOUT)
            .wait()
            .map_err(zerr(link.locator(), "control query"))?;
        match replies.recv() {
            Ok(reply) => match reply.into_result() {
                Ok(sample) => open_envelope(&sample.payload().to_bytes()),
                // The gateway answers refusals in the envelope: an error
                // reply is Zenoh's own (a query cut short when the link
                // or the daemon went), not the daemon's answer.
                Err(e) => Err(IpcError::Unreachable {
                    endpoint: link.locator().as_str().to_string(),
                    detail: format!(
                        "the control request was cut short ({})",
                        e.payload().try_to_string().unwrap_or_default()
                    ),
                }),
            },
            // The query ended without an answer: the daemon is gone, or
            // out of sight, or slower than CONTROL_TIMEOUT.
            Err(_) => {
                self.watch.check_now()?;
                if start.elapsed() >= CONTROL_TIMEOUT {
                    return Err(IpcError::Timeout {
                        what: format!("the answer of the daemon at {}", link.locator().as_str()),
                        waited_ms: start.elapsed().as_millis() as u64,
                    });
                }
                Err(IpcError::Unreachable {
                    endpoint: link.locator().as_str().to_string(),
                    detail: "the control request reached no daemon".into(),
                })
            }
        }
    }

    /// A watch on the daemon this client connected to.
    pub(crate) fn watch(&self) -> super::DaemonWatch {
        self.watch.duplicate()
    }

    /// `call`, with the answer parsed into `T`.
    pub fn call_as<T: serde::de::DeserializeOwned>(
        &self,
        req: &ControlRequest,
    ) -> Result<T, IpcError> {
        serde_json::from_value(self.call(req)?).map_err(|e| IpcError::Protocol(e.to_string()))
    }

    /// The daemon's status.
    pub fn status(&self) -> Result<DaemonStatus, IpcError> {
        self.call_as(&ControlRequest::Status)
    }

    /// The data root, or a remote daemon's locator as a path.
    pub fn root(&self) -> &Path {
        &self.path
    }

    /// Where this client's daemon is.
    pub fn endpoint(&self) -> &Endpoint {
        &self.endpoint
    }

    /// The remote link, for a remote daemon.
    pub(crate) fn link(&self) -> Option<&Arc<Link>> {
        match &*self.link {
            ControlLink::Remote { link } => Some(link),
            ControlLink::Local { .. } => None,
        }
    }
}

/// Reads an answer's envelope.
pub(crate) fn open_envelope(bytes: &[u8]) -> Result<serde_json::Value, IpcError> {
    let v: Envelope =
        serde_json::from_slice(bytes).map_err(|e| IpcError::Protocol(e.to_string()))?;
    match v {
        Envelope::Error(e) => Err(IpcError::Refused(e)),
        Envelope::Ok(v) => Ok(v),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_limits_are_refused_not_sent_as_null() {
        for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let l = RateLimits { samples_per_insert: Some(v), ..RateLimits::default() };
            assert!(serde_json::to_vec(&l).is_err(), "samples_per_insert {v} was encoded");
            let l = RateLimits { error_buffer: v, ..RateLimits::default() };
            assert!(serde_json::to_vec(&l).is_err(), "error_buffer {v} was encoded");
        }
        let l = RateLimits { samples_per_insert: Some(2.5), ..RateLimits::default() };
        let back: RateLimits = serde_json::from_slice(&serde_json::to_vec(&l).unwrap()).unwrap();
        assert_eq!(back, l);
    }
}
