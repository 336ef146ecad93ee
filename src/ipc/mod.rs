//! iceoryx2 plumbing shared by the daemon and the tools (`replay`, `watch`,
//! `status`): service names, nodes, and the one place each service's QoS is
//! set. The daemon creates its services first, so its QoS wins (iceoryx2:
//! the first creator fixes it; openers that ask for nothing get it).

pub mod messages;

use crate::error::{Error, Result};
use crate::scan::Point;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use messages::{DriftAlert, ExtrinsicEstimate, ScanHeader};

/// Where the services live.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct IpcConfig {
    /// First component of every service name: `<root>/scan/<sensor>`,
    /// `<root>/<pair>/estimate`, `<root>/<pair>/alert`.
    pub service_root: String,
    /// iceoryx2's file prefix (`global.prefix`): processes with different
    /// prefixes never see each other (tests run beside a live daemon).
    pub iceoryx_prefix: String,
    /// Scans a sensor's subscriber buffers; when the daemon falls behind
    /// the oldest is overwritten (safe overflow), the driver never blocks.
    pub scan_buffer: usize,
    /// Largest scan (points) a publisher loans up front; larger loans grow
    /// the segment (power-of-two strategy).
    pub initial_max_points: usize,
}

impl Default for IpcConfig {
    fn default() -> Self {
        IpcConfig {
            service_root: "selfcal".into(),
            iceoryx_prefix: "iox2_".into(),
            scan_buffer: 4,
            initial_max_points: 65_536,
        }
    }
}

/// The scan service of a sensor.
pub type ScanService = publish_subscribe::PortFactory<ipc::Service, [Point], ScanHeader>;
/// A scan publisher.
pub type ScanPublisher = Publisher<ipc::Service, [Point], ScanHeader>;
/// A scan subscriber.
pub type ScanSubscriber = Subscriber<ipc::Service, [Point], ScanHeader>;
/// An event service (wake-ups next to a pub/sub service of the same name).
pub type EventService = event::PortFactory<ipc::Service>;
/// The estimate service of a pair.
pub type EstimateService = publish_subscribe::PortFactory<ipc::Service, ExtrinsicEstimate, ()>;
/// The alert service of a pair.
pub type AlertService = publish_subscribe::PortFactory<ipc::Service, DriftAlert, ()>;
/// The iceoryx2 service flavour used throughout (inter-process).
pub type Ipc = iceoryx2::service::ipc::Service;
pub use iceoryx2::port::listener::Listener as EventListener;
pub use iceoryx2::port::notifier::Notifier as EventNotifier;

fn ipc_err(what: &str, e: impl std::fmt::Debug) -> Error {
    Error::Ipc(format!("{what}: {e:?}"))
}

/// Service name of a sensor's scans.
pub fn scan_service_name(cfg: &IpcConfig, sensor: &str) -> String {
    format!("{}/scan/{sensor}", cfg.service_root)
}

/// Name of a pair (`<reference>-<target>`).
pub fn pair_name(reference: &str, target: &str) -> String {
    format!("{reference}-{target}")
}

/// Service name of a pair's estimates.
pub fn estimate_service_name(cfg: &IpcConfig, pair: &str) -> String {
    format!("{}/{pair}/estimate", cfg.service_root)
}

/// Service name of a pair's alerts (pub/sub and event).
pub fn alert_service_name(cfg: &IpcConfig, pair: &str) -> String {
    format!("{}/{pair}/alert", cfg.service_root)
}

/// The iceoryx2 config for `cfg` (passing one explicitly also keeps
/// iceoryx2 from looking for `config/iceoryx2.toml` in the working directory).
pub fn iceoryx_config(cfg: &IpcConfig) -> Result<Config> {
    let mut c = Config::default();
    c.global.prefix = FileName::new(cfg.iceoryx_prefix.as_bytes()).map_err(|e| Error::Config {
        key: "ipc.iceoryx_prefix".into(),
        msg: format!("not a valid file-name prefix: {e:?}"),
    })?;
    Ok(c)
}

/// A node that leaves signals to us: the daemon handles SIGTERM/SIGINT
/// itself and must shut its threads down in order.
pub fn node(cfg: &IpcConfig, name: &str) -> Result<Node<ipc::Service>> {
    let c = iceoryx_config(cfg)?;
    let n = NodeName::new(name).map_err(|e| ipc_err("node name", e))?;
    NodeBuilder::new()
        .config(&c)
        .name(&n)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("create node", e))
}

/// Removes the domain-wide node counter iceoryx2 keeps in shared memory for
/// `cfg.iceoryx_prefix` (one 16-byte segment per prefix, never removed by
/// iceoryx2 itself). For private prefixes (tests, `selfcal demo`) once every
/// process of that prefix has ended: removing it under a live node would
/// let two nodes share an id. Returns whether a segment was there.
pub fn remove_private_domain(cfg: &IpcConfig) -> Result<bool> {
    let c = iceoryx_config(cfg)?;
    // SAFETY: the caller guarantees no process uses this prefix any more.
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&c) }.map_err(|e| ipc_err("remove domain segment", e))
}

fn service_name(s: &str) -> Result<ServiceName> {
    ServiceName::new(s).map_err(|e| ipc_err(&format!("service name {s:?}"), e))
}

/// Opens (or creates, with the daemon's QoS) a sensor's scan service.
pub fn scan_service(node: &Node<ipc::Service>, cfg: &IpcConfig, sensor: &str) -> Result<ScanService> {
    let name = scan_service_name(cfg, sensor);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[Point]>()
        .user_header::<ScanHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(cfg.scan_buffer.max(1))
        .history_size(0)
        // A restarted driver may meet its dead predecessor's port until cleanup.
        .max_publishers(4)
        .max_subscribers(4)
        .open_or_create()
        .map_err(|e| ipc_err(&format!("scan service {name}"), e))
}

/// Opens (or creates) the event service beside a pub/sub service.
pub fn event_service(node: &Node<ipc::Service>, name: &str) -> Result<EventService> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| ipc_err(&format!("event service {name}"), e))
}

/// Opens (or creates) a pair's estimate service; the newest estimate is
/// kept for late subscribers (`selfcal status`).
pub fn estimate_service(node: &Node<ipc::Service>, cfg: &IpcConfig, pair: &str) -> Result<EstimateService> {
    let name = estimate_service_name(cfg, pair);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<ExtrinsicEstimate>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(4)
        .open_or_create()
        .map_err(|e| ipc_err(&format!("estimate service {name}"), e))
}

/// Opens (or creates) a pair's alert service; recent alerts are kept for
/// late subscribers.
pub fn alert_service(node: &Node<ipc::Service>, cfg: &IpcConfig, pair: &str) -> Result<AlertService> {
    let name = alert_service_name(cfg, pair);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<DriftAlert>()
        .enable_safe_overflow(true)
        .history_size(8)
        .subscriber_max_buffer_size(8)
        .open_or_create()
        .map_err(|e| ipc_err(&format!("alert service {name}"), e))
}

/// A scan publisher that can grow to any scan size.
pub fn scan_publisher(svc: &ScanService, cfg: &IpcConfig) -> Result<ScanPublisher> {
    svc.publisher_builder()
        .initial_max_slice_len(cfg.initial_max_points.max(1))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| ipc_err("scan publisher", e))
}

/// Publishes one scan and wakes the subscriber.
pub fn publish_scan(
    publisher: &ScanPublisher,
    notifier: &Notifier<ipc::Service>,
    sensor: &[u8; messages::SENSOR_NAME_LEN],
    seq: u64,
    stamp_ns: u64,
    points: &[Point],
) -> Result<()> {
    let mut sample = publisher.loan_slice_uninit(points.len()).map_err(|e| ipc_err("loan scan", e))?;
    *sample.user_header_mut() = ScanHeader {
        version: messages::IPC_VERSION,
        point_count: points.len() as u32,
        seq,
        stamp_ns,
        sensor: *sensor,
    };
    let sample = sample.write_from_slice(points);
    sample.send().map_err(|e| ipc_err("send scan", e))?;
    notifier.notify().map_err(|e| ipc_err("notify", e))?;
    Ok(())
}

/// Blocks up to `timeout` for an event, then drains every pending one
/// (an undrained listener wakes the next wait at once).
pub fn wait_drain(listener: &Listener<ipc::Service>, timeout: std::time::Duration) -> Result<bool> {
    let mut any = false;
    listener
        .timed_wait(|_| any = true, timeout)
        .map_err(|e| ipc_err("listener wait", e))?;
    if any {
        listener.try_wait(|_| {}).map_err(|e| ipc_err("listener drain", e))?;
    }
    Ok(any)
}

/// Number of subscribers connected to a scan service.
pub fn scan_subscribers(svc: &ScanService) -> usize {
    svc.dynamic_config().number_of_subscribers()
}
