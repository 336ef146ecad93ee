//! One pair thread of the daemon: the adapter around the pair's
//! [`PairPolicy`]. It takes the sensor threads' messages, follows the
//! store, carries out the policy's actions (alerts on iceoryx2, applies
//! into the store) and publishes the estimate on the wall clock.

use super::policy::{Action, PairPolicy};
use super::{LiveCounters, PairState, TrackMsg, POLL, STATE_FILE};
use crate::daemon::Config;
use crate::error::{Error, Result};
use crate::geometry::PoseDeg;
use crate::ipc::{self, messages as msg, AlertService, EstimateService, EventNotifier, EventService, Ipc};
use crate::store::Store;
use crossbeam_channel::{Receiver, Sender};
use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The loop of one pair: messages in, the policy's step, its actions out,
/// until `stop`; then the state saved.
#[allow(clippy::too_many_arguments)]
pub(super) fn pair_thread(
    cfg: &Config,
    ti: usize,
    deployed_sensors: BTreeMap<String, PoseDeg>,
    st: PairState,
    rx_ref: Receiver<TrackMsg>,
    rx_tgt: Receiver<TrackMsg>,
    live: &[LiveCounters],
    store: &Mutex<Store>,
    stop: &AtomicBool,
    ready: &Sender<Result<()>>,
) -> Result<PairState> {
    let name = ipc::pair_name(&cfg.sensors[0].name, &cfg.sensors[ti].name);
    let ports = match Ports::open(cfg, &name) {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(Error::Ipc(e.to_string())));
            return Err(e);
        }
    };
    let _ = ready.send(Ok(()));
    let deployed_version = store.lock().ok().and_then(|s| s.current().ok().flatten()).map_or(0, |v| v.version);
    let mut policy = PairPolicy::new(cfg, ti, name, deployed_sensors, deployed_version, st);
    let mut complaints = StoreComplaints::default();
    let mut next_store_check = Instant::now();
    let mut next_publish = Instant::now();
    let save_period = Duration::from_secs_f64(cfg.daemon.state_period_s.max(1.0));
    let mut next_save = Instant::now() + save_period;
    while !stop.load(Ordering::Relaxed) {
        receive(&mut policy, &rx_ref, &rx_tgt);
        // A version someone else deployed: once a second, a file read.
        if Instant::now() >= next_store_check {
            next_store_check = Instant::now() + Duration::from_secs(1);
            let (r, t) = policy.sensors();
            let sensors = [r.name.as_str(), t.name.as_str()];
            if let Some(v) = newer_deployed(store, policy.name(), sensors, policy.deployed_version(), &mut complaints) {
                policy.follow(v);
            }
        }
        for action in policy.step() {
            carry_out(&mut policy, action, &ports, store)?;
        }
        if Instant::now() >= next_publish {
            next_publish += Duration::from_secs_f64(cfg.daemon.estimate_period_s.max(0.05));
            if next_publish < Instant::now() {
                next_publish = Instant::now();
            }
            let e = policy.estimate_message(live[0].get(), live[ti].get());
            if let Err(e) = ports.estimate.send_copy(e) {
                tracing::warn!("estimate publish failed: {e:?}");
            }
        }
        if Instant::now() >= next_save {
            next_save = Instant::now() + save_period;
            save(store, policy.name(), policy.state());
        }
    }
    save(store, policy.name(), policy.state());
    Ok(policy.state().clone())
}

/// Waits up to `POLL` for the sensor threads' messages and hands them all over.
fn receive(policy: &mut PairPolicy, rx_ref: &Receiver<TrackMsg>, rx_tgt: &Receiver<TrackMsg>) {
    let mut got = Vec::new();
    crossbeam_channel::select! {
        recv(rx_ref) -> m => if let Ok(m) = m { got.push((true, m)) },
        recv(rx_tgt) -> m => if let Ok(m) = m { got.push((false, m)) },
        default(POLL) => {},
    }
    got.extend(rx_ref.try_iter().map(|m| (true, m)));
    got.extend(rx_tgt.try_iter().map(|m| (false, m)));
    for (is_ref, m) in got {
        policy.take(is_ref, m);
    }
}

/// One action of the policy: an alert published, an apply committed.
fn carry_out(policy: &mut PairPolicy, action: Action, ports: &Ports, store: &Mutex<Store>) -> Result<()> {
    match action {
        Action::Alert(a) => {
            if let Err(e) = ports.alert.send_copy(a) {
                tracing::error!("alert publish failed: {e:?}");
            }
            let _ = ports.alert_event.notify();
        }
        Action::Apply {
            reference,
            target,
            pose,
            reason,
        } => {
            let committed = store
                .lock()
                .map_err(|_| Error::Internal("store lock poisoned".into()))?
                .commit_sensor(&reference, &target, pose, &reason);
            match committed {
                Ok(v) => policy.committed(&v),
                Err(e) => policy.commit_failed(&e),
            }
        }
    }
    Ok(())
}

/// Writes a pair's state into `state.json`, beside the other pairs'.
fn save(store: &Mutex<Store>, name: &str, st: &PairState) {
    if let Ok(s) = store.lock() {
        let mut all: super::DaemonState = s.read_json(STATE_FILE).ok().flatten().unwrap_or_default();
        all.pairs.insert(name.to_string(), st.clone());
        if let Err(e) = s.write_json(STATE_FILE, &all) {
            tracing::warn!("could not save the daemon state: {e}");
        }
    }
}

/// The pair's iceoryx2 ports. Fields drop in order: the ports before
/// their services, the services before the node.
struct Ports {
    estimate: Publisher<Ipc, msg::ExtrinsicEstimate, ()>,
    alert: Publisher<Ipc, msg::DriftAlert, ()>,
    alert_event: EventNotifier<Ipc>,
    _services: (EstimateService, AlertService, EventService),
    _node: Node<Ipc>,
}

impl Ports {
    fn open(cfg: &Config, pair: &str) -> Result<Ports> {
        let ipc_err = |e: &dyn std::fmt::Debug| Error::Ipc(format!("{pair}: {e:?}"));
        let node = ipc::node(&cfg.ipc, &format!("selfcal-{pair}"))?;
        let est = ipc::estimate_service(&node, &cfg.ipc, pair)?;
        let alert = ipc::alert_service(&node, &cfg.ipc, pair)?;
        let alert_ev = ipc::event_service(&node, &ipc::alert_service_name(&cfg.ipc, pair))?;
        Ok(Ports {
            estimate: est.publisher_builder().create().map_err(|e| ipc_err(&e))?,
            alert: alert.publisher_builder().create().map_err(|e| ipc_err(&e))?,
            alert_event: alert_ev.notifier_builder().create().map_err(|e| ipc_err(&e))?,
            _services: (est, alert, alert_ev),
            _node: node,
        })
    }
}

/// What the store check last complained about, so each is said once.
#[derive(Default)]
struct StoreComplaints {
    unreadable: Option<String>,
    refused: Option<u32>,
}

/// The store's current version when this pair should test against it from
/// now on: not the one it deployed last, and holding both its sensors.
/// An unreadable store or a version lacking a sensor keeps the deployed
/// value, and is logged once.
fn newer_deployed(
    store: &Mutex<Store>,
    pair: &str,
    sensors: [&str; 2],
    deployed_version: u32,
    said: &mut StoreComplaints,
) -> Option<crate::store::CalibrationVersion> {
    let v = match store.lock().ok()?.current() {
        Ok(v) => {
            said.unreadable = None;
            v?
        }
        Err(e) => {
            let msg = e.to_string();
            if said.unreadable.as_ref() != Some(&msg) {
                tracing::error!(pair = %pair, "store unreadable, keeping the deployed value: {msg}");
                said.unreadable = Some(msg);
            }
            return None;
        }
    };
    if v.version == deployed_version {
        return None;
    }
    if !sensors.iter().all(|s| v.sensors.contains_key(*s)) {
        if said.refused != Some(v.version) {
            tracing::warn!(pair = %pair, version = v.version, "the store's version lacks a sensor of this pair: keeping the deployed value");
            said.refused = Some(v.version);
        }
        return None;
    }
    Some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_newer_version_is_followed_only_when_whole_and_readable() {
        let dir = std::env::temp_dir().join(format!("selfcal-daemon-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Mutex::new(Store::open(&dir).unwrap());
        let mut said = StoreComplaints::default();
        let both = ["front", "rear"];
        let poses = |names: &[&str]| names.iter().map(|n| (n.to_string(), PoseDeg::default())).collect();
        // Nothing deployed yet.
        assert!(newer_deployed(&store, "front-rear", both, 0, &mut said).is_none());
        let v1 = store.lock().unwrap().commit("front", poses(&both), "one").unwrap();
        assert_eq!(
            newer_deployed(&store, "front-rear", both, 0, &mut said).map(|v| v.version),
            Some(v1.version)
        );
        // The one already deployed is not news.
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        // A version without this pair's target is refused, once said.
        let v2 = store.lock().unwrap().commit("front", poses(&["front", "left"]), "two").unwrap();
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        assert_eq!(said.refused, Some(v2.version));
        // A truncated current.json keeps the deployed value, no panic.
        std::fs::write(dir.join("current.json"), "{\"version\": 3, \"sens").unwrap();
        assert!(newer_deployed(&store, "front-rear", both, v1.version, &mut said).is_none());
        assert!(said.unreadable.is_some());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
