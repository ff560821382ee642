//! The params channel: a learner publishes policy parameters (an opaque
//! byte blob with a version number); actors read the newest without
//! blocking. iceoryx2 publish-subscribe with history 1 and overwrite: a
//! slow actor sees only the latest; one that joins after the last publish
//! gets it at the publisher's next `publish` or `refresh`. Remote (see
//! [`crate::remote`]): Zenoh puts on the experiment's params key, read
//! through a ring of one (newest wins); a reader that joins asks the
//! daemon's gateway for the latest it has seen.

use super::{ipc_err, names, service_name, IpcError, Svc};
use crate::remote::{keys, zerr, Endpoint, Link};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::path::Path;
use std::sync::Arc;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::sample::Sample;
use zenoh::Wait;

/// Publishes parameters of one experiment.
pub struct ParamsPublisher {
    ports: super::Owned<PubPorts>,
}

enum PubPorts {
    // Dropped before the node (fields drop in order).
    Local { publisher: Publisher<Svc, [u8], ()>, _node: Node<Svc> },
    Remote { link: Arc<Link>, publisher: zenoh::pubsub::Publisher<'static> },
}

/// Reads the newest parameters of one experiment.
pub struct ParamsReader {
    ports: super::Owned<ReadPorts>,
    version: Option<u64>,
}

enum ReadPorts {
    Local {
        subscriber: Subscriber<Svc, [u8], ()>,
        _node: Node<Svc>,
    },
    Remote {
        subscriber: zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>,
        first: Option<Vec<u8>>,
    },
}

type Service = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>;

/// A node and the params service of `experiment` (created by the daemon).
fn open_service(
    root: &Path,
    node_name: &str,
    experiment: &str,
) -> Result<(Node<Svc>, Service), IpcError> {
    let node = super::node(root, node_name)?;
    let svc = node
        .service_builder(&service_name(&names::params(experiment))?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(ipc_err("open the params service (does the experiment exist?)"))?;
    Ok((node, svc))
}

impl ParamsPublisher {
    /// Opens the params of `experiment` of the daemon of `root`, or of the
    /// remote daemon `RAED_CONNECT` names.
    pub fn open(root: &Path, experiment: &str) -> Result<ParamsPublisher, IpcError> {
        ParamsPublisher::open_at(&Endpoint::from_env(root)?, experiment)
    }

    pub fn open_at(endpoint: &Endpoint, experiment: &str) -> Result<ParamsPublisher, IpcError> {
        let root = match endpoint {
            Endpoint::Local(root) => root,
            Endpoint::Remote(at) => {
                let link = Link::to(at)?;
                let publisher = link
                    .session()
                    .declare_publisher(keys::params(experiment))
                    .wait()
                    .map_err(zerr(at, "params publisher"))?;
                let ports = super::Owned::new(PubPorts::Remote { link, publisher });
                return Ok(ParamsPublisher { ports });
            }
        };
        let (node, svc) = open_service(root, "raed-params-pub", experiment)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(ipc_err("params publisher"))?;
        Ok(ParamsPublisher { ports: super::Owned::new(PubPorts::Local { publisher, _node: node }) })
    }

    /// Connects readers that joined since the last call and hands them the
    /// newest parameters (iceoryx2 delivers history on connection). Cheap;
    /// call it in the training loop between publishes.
    pub fn refresh(&self) -> Result<(), IpcError> {
        self.ports.check("params publisher")?;
        use iceoryx2::port::update_connections::UpdateConnections;
        match &*self.ports {
            PubPorts::Local { publisher, .. } => {
                publisher.update_connections().map_err(ipc_err("update connections"))
            }
            // The gateway answers joining readers with the latest.
            PubPorts::Remote { .. } => Ok(()),
        }
    }

    /// Publishes `blob` as version `version` (8 bytes of version, then the blob).
    pub fn publish(&self, version: u64, blob: &[u8]) -> Result<(), IpcError> {
        self.ports.check("params publisher")?;
        let publisher = match &*self.ports {
            PubPorts::Local { publisher, .. } => publisher,
            PubPorts::Remote { link, publisher } => {
                let mut bytes = Vec::with_capacity(8 + blob.len());
                bytes.extend_from_slice(&version.to_le_bytes());
                bytes.extend_from_slice(blob);
                return publisher.put(bytes).wait().map_err(zerr(link.locator(), "publish params"));
            }
        };
        let mut s = publisher.loan_slice_uninit(8 + blob.len()).map_err(ipc_err("loan"))?;
        let p = s.payload_mut();
        for (d, b) in p.iter_mut().zip(version.to_le_bytes().iter().chain(blob)) {
            d.write(*b);
        }
        // SAFETY: all 8 + blob.len() bytes were written above.
        unsafe { s.assume_init() }.send().map_err(ipc_err("publish params"))?;
        Ok(())
    }
}

impl ParamsReader {
    /// Opens the params of `experiment` of the daemon of `root`, or of the
    /// remote daemon `RAED_CONNECT` names.
    pub fn open(root: &Path, experiment: &str) -> Result<ParamsReader, IpcError> {
        ParamsReader::open_at(&Endpoint::from_env(root)?, experiment)
    }

    pub fn open_at(endpoint: &Endpoint, experiment: &str) -> Result<ParamsReader, IpcError> {
        let root = match endpoint {
            Endpoint::Local(root) => root,
            Endpoint::Remote(at) => {
                let link = Link::to(at)?;
                let session = link.session();
                let subscriber = session
                    .declare_subscriber(keys::params(experiment))
                    .with(RingChannel::new(1))
                    .wait()
                    .map_err(zerr(at, "params subscriber"))?;
                // The latest the gateway has (none before the first publish).
                let replies = session
                    .get(keys::params(experiment))
                    .consolidation(zenoh::query::ConsolidationMode::None)
                    .timeout(super::control::CONTROL_TIMEOUT)
                    .wait()
                    .map_err(zerr(at, "params query"))?;
                let first = match replies.recv() {
                    Ok(r) => match r.into_result() {
                        Ok(s) => Some(s.payload().to_bytes().into_owned()),
                        Err(e) => {
                            return Err(IpcError::Refused(
                                e.payload()
                                    .try_to_string()
                                    .map_or_else(|_| "params".into(), |s| s.into_owned()),
                            ))
                        }
                    },
                    Err(_) => None,
                };
                let ports = ReadPorts::Remote { subscriber, first: first.filter(|b| b.len() >= 8) };
                return Ok(ParamsReader { ports: super::Owned::new(ports), version: None });
            }
        };
        let (node, svc) = open_service(root, "raed-params-sub", experiment)?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(ipc_err("params subscriber"))?;
        let ports = super::Owned::new(ReadPorts::Local { subscriber, _node: node });
        Ok(ParamsReader { ports, version: None })
    }

    /// The newest parameters published since the last call, if any: their
    /// version and bytes. Never blocks.
    pub fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>, IpcError> {
        self.ports.check("params reader")?;
        let mut newest = None;
        let split = |p: &[u8]| {
            (p.len() >= 8).then(|| {
                let mut v = [0u8; 8];
                v.copy_from_slice(&p[..8]);
                (u64::from_le_bytes(v), p[8..].to_vec())
            })
        };
        match &mut *self.ports {
            ReadPorts::Local { subscriber, .. } => {
                while let Some(s) = subscriber.receive().map_err(ipc_err("receive params"))? {
                    newest = split(s.payload()).or(newest);
                }
            }
            ReadPorts::Remote { subscriber, first } => {
                newest = first.take().and_then(|b| split(&b));
                while let Ok(Some(s)) = subscriber.try_recv() {
                    newest = split(&s.payload().to_bytes()).or(newest);
                }
                // Newest wins: an older version (the gateway's answer racing
                // a publish) is not handed out after a newer one.
                if newest.as_ref().is_some_and(|(v, _)| self.version.is_some_and(|c| *v < c)) {
                    newest = None;
                }
            }
        }
        if let Some((v, _)) = &newest {
            self.version = Some(*v);
        }
        Ok(newest)
    }

    /// Version of the newest parameters seen so far.
    pub fn version(&self) -> Option<u64> {
        self.version
    }
}
