//! The params channel: a learner publishes policy parameters (an opaque
//! byte blob with a version number); actors read the newest without
//! blocking. iceoryx2 publish-subscribe with history 1 and overwrite: a
//! slow actor sees only the latest; one that joins after the last publish
//! gets it at the publisher's next `publish` or `refresh`.

use super::{ipc_err, names, service_name, IpcError, Svc};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::path::Path;

/// Publishes parameters of one experiment.
pub struct ParamsPublisher {
    _node: Node<Svc>,
    publisher: Publisher<Svc, [u8], ()>,
}

/// Reads the newest parameters of one experiment.
pub struct ParamsReader {
    _node: Node<Svc>,
    subscriber: Subscriber<Svc, [u8], ()>,
    version: Option<u64>,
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
    pub fn open(root: &Path, experiment: &str) -> Result<ParamsPublisher, IpcError> {
        let (node, svc) = open_service(root, "raed-params-pub", experiment)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(ipc_err("params publisher"))?;
        Ok(ParamsPublisher { _node: node, publisher })
    }

    /// Connects readers that joined since the last call and hands them the
    /// newest parameters (iceoryx2 delivers history on connection). Cheap;
    /// call it in the training loop between publishes.
    pub fn refresh(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher.update_connections().map_err(ipc_err("update connections"))
    }

    /// Publishes `blob` as version `version` (8 bytes of version, then the blob).
    pub fn publish(&self, version: u64, blob: &[u8]) -> Result<(), IpcError> {
        let mut s = self.publisher.loan_slice_uninit(8 + blob.len()).map_err(ipc_err("loan"))?;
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
    pub fn open(root: &Path, experiment: &str) -> Result<ParamsReader, IpcError> {
        let (node, svc) = open_service(root, "raed-params-sub", experiment)?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(ipc_err("params subscriber"))?;
        Ok(ParamsReader { _node: node, subscriber, version: None })
    }

    /// The newest parameters published since the last call, if any: their
    /// version and bytes. Never blocks.
    pub fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>, IpcError> {
        let mut newest = None;
        while let Some(s) = self.subscriber.receive().map_err(ipc_err("receive params"))? {
            let p = s.payload();
            if p.len() >= 8 {
                let mut v = [0u8; 8];
                v.copy_from_slice(&p[..8]);
                newest = Some((u64::from_le_bytes(v), p[8..].to_vec()));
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
