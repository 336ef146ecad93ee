//! `PairMonitor`: the always-on check of one sensor pair. It keeps a
//! bounded recent trajectory of each sensor (fixed-capacity ring buffers),
//! builds the window's motion pairs, re-fits X on them and tests the
//! deployed extrinsic for drift with hysteresis. The daemon's pair thread
//! drives it with `TrackUpdate`s; tests drive it directly.

use crate::geometry::Se2;
use crate::handeye::drift::{DriftConfig, DriftDetector, DriftTest};
use crate::handeye::sequential::{ChangeAlarm, SequentialConfig, SequentialTest};
use crate::handeye::{motion_pairs, HandEyeConfig, PairConfig, PairStats, TrajSample};
use std::collections::VecDeque;

/// The most samples a history holds, whatever its length in seconds: its
/// memory is reserved once, so a sensor faster than configured shortens
/// its history (50 s at up to 40 Hz) instead of growing it.
pub const HISTORY_CAPACITY: usize = 2048;

/// Something kept by its sensor stamp.
pub trait Stamped {
    /// The stamp (ns).
    fn stamp_ns(&self) -> u64;
}

impl Stamped for TrajSample {
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

impl<T> Stamped for (u64, T) {
    fn stamp_ns(&self) -> u64 {
        self.0
    }
}

/// The recent past of one stream in sensor time: what is older than
/// `span_ns` behind the newest leaves, and at most `HISTORY_CAPACITY` stay.
#[derive(Debug, Clone)]
pub struct Recent<T> {
    items: VecDeque<T>,
    span_ns: u64,
}

impl<T: Stamped> Recent<T> {
    /// An empty history of `span_s` seconds.
    pub fn new(span_s: f64) -> Self {
        Recent {
            items: VecDeque::with_capacity(HISTORY_CAPACITY),
            span_ns: (span_s.max(0.0) * 1e9) as u64,
        }
    }

    /// Adds the newest item and lets the oldest go.
    pub fn push(&mut self, item: T) {
        let newest = item.stamp_ns();
        if self.items.len() == HISTORY_CAPACITY {
            self.items.pop_front();
        }
        self.items.push_back(item);
        while self.items.front().is_some_and(|f| f.stamp_ns() + self.span_ns < newest) {
            self.items.pop_front();
        }
    }

    /// Oldest first.
    pub fn iter(&self) -> impl DoubleEndedIterator<Item = &T> + ExactSizeIterator {
        self.items.iter()
    }

    /// Oldest first, to change in place (stamps must keep their order).
    pub fn iter_mut(&mut self) -> impl Iterator<Item = &mut T> {
        self.items.iter_mut()
    }

    /// Oldest first, as one slice (rotates the buffer when it wraps,
    /// which the pushes after make rare).
    pub fn as_slice(&mut self) -> &[T] {
        self.items.make_contiguous()
    }

    /// The newest item.
    pub fn newest(&self) -> Option<&T> {
        self.items.back()
    }

    /// The oldest item.
    pub fn oldest(&self) -> Option<&T> {
        self.items.front()
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        self.items.clear();
    }
}

/// Monitor settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct MonitorConfig {
    /// Length of the sliding window (s); at most `history_s`.
    pub window_s: f64,
    /// What each pair keeps of each sensor (s): trajectories, ground fits,
    /// scans; the span a change's refits are followed over.
    pub history_s: f64,
    /// Time between decisions (s).
    pub decision_period_s: f64,
    /// Read from older files and ignored: the monitor's motion pairs and
    /// hand-eye are `calibration.pairs` and `calibration.handeye`.
    #[serde(default, rename = "pairs", skip_serializing)]
    pub legacy_pairs: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "handeye", skip_serializing)]
    pub legacy_handeye: Option<serde::de::IgnoredAny>,
    /// Drift test.
    pub drift: DriftConfig,
    /// The sequential change test on every motion pair.
    pub sequential: SequentialConfig,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        MonitorConfig {
            window_s: 30.0,
            history_s: 50.0,
            decision_period_s: 1.0,
            legacy_pairs: None,
            legacy_handeye: None,
            drift: DriftConfig::default(),
            sequential: SequentialConfig::default(),
        }
    }
}

/// One decision of the monitor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// When (ns, the newest sample's stamp).
    pub stamp_ns: u64,
    /// The test on this window.
    pub test: DriftTest,
    /// A drift is suspected (hysteresis passed).
    pub suspect: bool,
    /// The window's pairing counters.
    pub pairs: PairStats,
}

/// The monitor of one (reference, target) pair.
#[derive(Debug)]
pub struct PairMonitor {
    /// Settings.
    pub cfg: MonitorConfig,
    pairs: PairConfig,
    handeye: HandEyeConfig,
    deployed: Se2,
    reference: Recent<TrajSample>,
    target: Recent<TrajSample>,
    detector: DriftDetector,
    sequential: SequentialTest,
    next_decision_ns: Option<u64>,
}

impl PairMonitor {
    /// A monitor of the deployed planar extrinsic `deployed` (levelled
    /// frames), on the calibration's motion pairs and hand-eye.
    pub fn new(deployed: Se2, cfg: MonitorConfig, pairs: PairConfig, handeye: HandEyeConfig) -> Self {
        PairMonitor {
            pairs,
            // No jackknife in the drift window: it is the one window meant
            // to hold a change, and blocks before and after a knock disagree
            // by the knock; widening the σ by that would count the change as
            // noise. The offline `calibrate` keeps it.
            handeye: HandEyeConfig {
                jackknife_blocks: 0,
                ..handeye
            },
            deployed,
            reference: Recent::new(cfg.history_s),
            target: Recent::new(cfg.history_s),
            detector: DriftDetector::new(cfg.drift),
            sequential: SequentialTest::new(
                cfg.sequential,
                nalgebra::Vector3::new(
                    cfg.drift.deployed_sigma_m,
                    cfg.drift.deployed_sigma_m,
                    cfg.drift.deployed_sigma_deg.to_radians(),
                ),
            ),
            next_decision_ns: None,
            cfg,
        }
    }

    /// The extrinsic under test.
    pub fn deployed(&self) -> Se2 {
        self.deployed
    }

    /// Changes the extrinsic under test (a new version was deployed, or the
    /// levelling of the frames was refined).
    pub fn set_deployed(&mut self, x: Se2) {
        self.deployed = x;
    }

    /// True while a drift is suspected.
    pub fn is_suspect(&self) -> bool {
        self.detector.suspect()
    }

    /// Forgets a suspicion (after a refinement dismissed or applied it);
    /// the sequential test starts over on the deployed value.
    pub fn reset_suspicion(&mut self) {
        self.detector = DriftDetector::new(self.cfg.drift);
        self.sequential.rearm();
    }

    /// Takes a change the sequential test found as the suspicion: only
    /// windows that could see it clear it.
    pub fn suspect_change(&mut self, change: nalgebra::Vector3<f64>) {
        self.detector.suspect_change(change);
    }

    /// The sequential test over the pairs completed since the last call.
    /// Once it has alarmed it waits for the suspicion to be resolved, and
    /// starts over when the window tests clear it.
    pub fn poll_change(&mut self) -> Option<ChangeAlarm> {
        if !self.cfg.sequential.enabled {
            return None;
        }
        if self.sequential.latched() && !self.detector.suspect() {
            self.sequential.rearm();
        }
        // Only the tail the test has not consumed, with a sample before it.
        let from = self.sequential.needs_from();
        let tail = |h: &Recent<TrajSample>| -> Vec<TrajSample> {
            let before = h.iter().take_while(|s| s.stamp_ns < from).count();
            h.iter().skip(before.saturating_sub(1)).copied().collect()
        };
        let (r, t) = (tail(&self.reference), tail(&self.target));
        let alarm = self.sequential.update(&r, &t, &self.deployed, &self.pairs);
        let st = self.sequential.state;
        tracing::trace!(
            stamp_ns = r.last().map_or(0, |s| s.stamp_ns),
            d2 = st.statistic,
            threshold = st.threshold,
            dof = st.dof,
            "sequential"
        );
        alarm
    }

    /// Restores a suspicion (state resumed after a restart).
    pub fn restore_suspicion(&mut self, suspect: bool) {
        self.detector.restore(suspect);
    }

    /// The bounded trajectories held, oldest first: (reference, target).
    pub fn histories(&self) -> (Vec<TrajSample>, Vec<TrajSample>) {
        (self.reference.iter().copied().collect(), self.target.iter().copied().collect())
    }

    /// The oldest reference stamp held (ns).
    pub fn oldest_reference_ns(&self) -> Option<u64> {
        self.reference.oldest().map(|s| s.stamp_ns)
    }

    /// The path length each held trajectory covers (m): reference, target.
    pub fn distances(&self) -> (f64, f64) {
        let along = |h: &Recent<TrajSample>| h.iter().zip(h.iter().skip(1)).map(|(a, b)| (b.pose.t() - a.pose.t()).norm()).sum();
        (along(&self.reference), along(&self.target))
    }

    /// Moves every target stamp held through `f` (a clock offset resolved
    /// later), keeping the detector's state. `f` must keep the order.
    pub fn restamp_target(&mut self, f: impl Fn(u64) -> u64) {
        self.target.iter_mut().for_each(|s| s.stamp_ns = f(s.stamp_ns));
        self.sequential.forget_pairs();
    }

    /// Forgets both trajectories and the suspicion: their stamps no longer
    /// apply (a clock stepped back, and a track restarted on it).
    pub fn forget_history(&mut self) {
        self.reference.clear();
        self.target.clear();
        self.next_decision_ns = None;
        self.reset_suspicion();
        self.sequential.forget();
    }

    /// Adds a reference sample; out-of-order samples are ignored (false).
    pub fn push_reference(&mut self, s: TrajSample) -> bool {
        push(&mut self.reference, s)
    }

    /// Adds a target sample; out-of-order samples are ignored (false).
    pub fn push_target(&mut self, s: TrajSample) -> bool {
        push(&mut self.target, s)
    }

    /// Runs a decision when one is due: the window's pairs, the re-fit, the test.
    pub fn poll(&mut self) -> Option<Decision> {
        let now = self.reference.newest()?.stamp_ns.min(self.target.newest()?.stamp_ns);
        let due = *self
            .next_decision_ns
            .get_or_insert(now + (self.cfg.window_s.min(10.0) * 1e9) as u64);
        if now < due {
            return None;
        }
        self.next_decision_ns = Some(now + (self.cfg.decision_period_s * 1e9) as u64);
        let from = now.saturating_sub((self.cfg.window_s * 1e9) as u64);
        let window = |h: &Recent<TrajSample>| -> Vec<TrajSample> { h.iter().filter(|s| s.stamp_ns >= from).copied().collect() };
        let (pairs, stats) = motion_pairs(
            &window(&self.reference),
            &window(&self.target),
            self.deployed.t().norm(),
            &self.pairs,
        );
        let test = self.detector.test(&pairs, &self.deployed, &self.handeye)?;
        Some(Decision {
            stamp_ns: now,
            test,
            suspect: self.detector.suspect(),
            pairs: stats,
        })
    }
}

fn push(h: &mut Recent<TrajSample>, s: TrajSample) -> bool {
    if h.newest().is_some_and(|r| s.stamp_ns <= r.stamp_ns) {
        return false;
    }
    h.push(s);
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn monitor_of(x: Se2) -> PairMonitor {
        PairMonitor::new(x, MonitorConfig::default(), PairConfig::default(), HandEyeConfig::default())
    }

    #[test]
    fn a_history_is_seconds_at_any_rate_and_never_more_than_its_capacity() {
        // 40 s at 20 Hz and at 10 Hz both keep the last 25 s.
        for hz in [10u64, 20] {
            let mut h = Recent::new(25.0);
            for k in 0..40 * hz {
                h.push((k * 1_000_000_000 / hz, ()));
            }
            let span = h.newest().unwrap().0 - h.oldest().unwrap().0;
            assert_eq!(span, 25_000_000_000, "{hz} Hz");
            assert_eq!(h.iter().len() as u64, 25 * hz + 1);
        }
        // A stream far faster than the capacity allows keeps the newest.
        let mut h = Recent::new(25.0);
        for k in 0..3 * HISTORY_CAPACITY as u64 {
            h.push((k * 1_000_000, ()));
        }
        assert_eq!(h.iter().len(), HISTORY_CAPACITY);
        assert_eq!(h.newest().unwrap().0, (3 * HISTORY_CAPACITY as u64 - 1) * 1_000_000);
    }

    /// Reference on a slalom; target rigidly attached by `x(t)`.
    fn drive(mon: &mut PairMonitor, from_s: f64, to_s: f64, x: Se2, noise: &mut crate::rng::Rng) -> Vec<Decision> {
        drive_at(mon, from_s, to_s, x, noise, |_| 8.0)
    }

    /// `drive` at a speed (m/s) over time: the slalom's yaw rate goes with
    /// the speed, as a steered car's does.
    fn drive_at(
        mon: &mut PairMonitor,
        from_s: f64,
        to_s: f64,
        x: Se2,
        noise: &mut crate::rng::Rng,
        speed: impl Fn(f64) -> f64,
    ) -> Vec<Decision> {
        let vehicle = |t: f64| {
            // Integrate a slalom: 8 m/s, yaw rate 0.3·sin(0.4 t).
            let n = (t / 0.01) as usize;
            let mut p = Se2::IDENTITY;
            for k in 0..n {
                let v = speed(k as f64 * 0.01);
                let w = 0.3 * (0.4 * k as f64 * 0.01).sin() * v / 8.0;
                p = p.compose(&Se2::exp(v * 0.01, 0.0, w * 0.01));
            }
            p
        };
        let cov = Matrix3::identity() * 1e-6;
        let mut out = Vec::new();
        let mut t = from_s;
        while t < to_s {
            let r = vehicle(t);
            let stamp = (1e9 * (100.0 + t)) as u64;
            mon.push_reference(TrajSample {
                stamp_ns: stamp,
                pose: r,
                cov,
                ok: true,
            });
            // The target's odometry frame is X at t = 0; its pose: X⁻¹ · R(t) · X.
            let tp = x.inverse().compose(&r).compose(&x);
            let tp = Se2::new(tp.x + 0.003 * noise.normal(), tp.y + 0.003 * noise.normal(), tp.theta);
            mon.push_target(TrajSample {
                stamp_ns: stamp + 30_000_000,
                pose: tp,
                cov,
                ok: true,
            });
            out.extend(mon.poll());
            t += 0.1;
        }
        out
    }

    #[test]
    fn quiet_without_drift_and_alerts_after_a_knock() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let mut mon = monitor_of(x);
        let mut rng = crate::rng::Rng::new(3);
        let d = drive(&mut mon, 0.0, 60.0, x, &mut rng);
        assert!(d.len() > 40, "{} decisions", d.len());
        assert!(d.iter().all(|d| !d.suspect), "false alarm");
        // The same monitor, deployed value now wrong by 5 cm / 0.5°.
        let mut mon = monitor_of(Se2::new(x.x + 0.05, x.y, x.theta - 0.5f64.to_radians()));
        let d = drive(&mut mon, 0.0, 30.0, x, &mut rng);
        let first = d.iter().position(|d| d.suspect).expect("drift not detected");
        assert!(d[first].stamp_ns < (1e9 * 120.0) as u64, "detected late");
    }

    /// A car standing for longer than the window (a long red light, a
    /// queue) leaves the window with motionless pairs only, which see no
    /// extrinsic at all: no decision then may raise a suspicion, nor clear
    /// one (before the fix, a suspected 5 cm / 0.5° error was cleared 23 s
    /// into the stand and raised again only after driving on).
    #[test]
    fn a_long_stand_neither_raises_nor_clears_a_suspicion() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let stand = |t: f64| if (25.0..95.0).contains(&t) { 0.0 } else { 8.0 };
        let mut rng = crate::rng::Rng::new(5);
        let mut mon = monitor_of(x);
        let d = drive_at(&mut mon, 0.0, 130.0, x, &mut rng, stand);
        assert!(d.iter().all(|d| !d.suspect), "false alarm");
        let after = d.iter().filter(|d| d.stamp_ns > (1e9 * (100.0 + 110.0)) as u64).count();
        assert!(after > 10, "{after} decisions after driving on");
        // Deployed value wrong by 5 cm / 0.5°: suspected before the stop,
        // and still suspected through it.
        let wrong = Se2::new(x.x + 0.05, x.y, x.theta - 0.5f64.to_radians());
        let mut mon = monitor_of(wrong);
        let d = drive_at(&mut mon, 0.0, 130.0, x, &mut rng, stand);
        let first = d.iter().position(|d| d.suspect).expect("drift not detected");
        assert!(d[first].stamp_ns < (1e9 * (100.0 + 25.0)) as u64, "detected only after the stand");
        let stood = d[first..].iter().filter(|d| d.stamp_ns < (1e9 * (100.0 + 95.0)) as u64);
        assert!(stood.clone().count() > 30, "{} decisions", stood.clone().count());
        assert!(stood.clone().all(|d| d.suspect), "cleared while standing");
        assert!(stood.clone().any(|d| !d.test.conclusive), "no window of the stand was inconclusive");
        assert!(d[first..].iter().all(|d| d.suspect), "cleared after driving on");
    }

    /// A clock resolved late moves the held target samples, not the
    /// verdicts: every sample is kept, in order, on the new stamps, and a
    /// suspicion raised before stays (the daemon decides what to forget).
    #[test]
    fn restamped_target_history_keeps_every_sample_and_the_state() {
        let x = Se2::new(-2.8, 0.05, 179.2f64.to_radians());
        let wrong = Se2::new(x.x + 0.05, x.y, x.theta - 0.5f64.to_radians());
        let mut mon = monitor_of(wrong);
        let mut rng = crate::rng::Rng::new(7);
        // `drive` stamps the target 30 ms after the reference.
        let d = drive(&mut mon, 0.0, 30.0, x, &mut rng);
        assert!(d.last().is_some_and(|d| d.suspect), "drift not detected");
        let (r0, t0) = mon.histories();
        mon.restamp_target(|t| t - 30_000_000);
        let (r1, t1) = mon.histories();
        assert_eq!(r0, r1);
        assert_eq!(t0.len(), t1.len());
        for (a, b) in t0.iter().zip(&t1) {
            assert_eq!(b.stamp_ns + 30_000_000, a.stamp_ns);
            assert_eq!((a.pose, a.ok), (b.pose, b.ok));
        }
        // The target's stamps are now the reference's.
        let tail = r1.len().min(t1.len());
        assert!(r1[r1.len() - tail..]
            .iter()
            .zip(&t1[t1.len() - tail..])
            .all(|(r, t)| r.stamp_ns == t.stamp_ns));
        assert!(mon.is_suspect());
        let more = drive(&mut mon, 30.0, 32.0, x, &mut rng);
        assert!(!more.is_empty() && more.iter().all(|d| d.suspect));
    }

    #[test]
    fn out_of_order_samples_are_ignored() {
        let mut mon = monitor_of(Se2::IDENTITY);
        let s = TrajSample {
            stamp_ns: 10,
            pose: Se2::IDENTITY,
            cov: Matrix3::identity(),
            ok: true,
        };
        assert!(mon.push_reference(s));
        assert!(!mon.push_reference(TrajSample { stamp_ns: 5, ..s }));
        assert!(!mon.push_reference(s));
    }
}
