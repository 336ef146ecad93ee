//! The target's clock: a step taken off the stamps held, the offset timed
//! from the rotations and moved onto everything the pair holds.

use super::*;

impl PairPolicy<'_> {
    /// A sensor's clock stepped back, and its thread restarted the track
    /// on the new stamps: everything held on the old ones is dropped (the
    /// windows, both histories, the clock's tracks, the epoch and any
    /// suspicion), as it can no longer be paired by stamp. What belongs to
    /// the setup stays: the deployed value, the counters, the target's
    /// clock offset. When both sensors share the clock that stepped, this
    /// runs once for each, a scan or so apart. The step itself is taken off
    /// the target's later stamps (`stepped_ns`), so a step of one sensor's
    /// clock alone still pairs; what the step's measure missed (a scan lost
    /// at the step: a period) the clock timing then resolves.
    pub(super) fn clock_stepped(&mut self, sensor: &SensorConfig, step_ns: i64) {
        tracing::warn!(
            pair = %self.name,
            sensor = %sensor.name,
            step_s = step_ns as f64 * 1e-9,
            target_ahead_s = self.stepped_ns as f64 * 1e-9,
            "a clock stepped back: the pair's windows start over"
        );
        self.monitor.forget_history();
        self.reference_window = Window::new(self.cfg.monitor.history_s);
        self.target_window = Window::new(self.cfg.monitor.history_s);
        self.clock_tracks.0.clear();
        self.clock_tracks.1.clear();
        self.next_clock_ns = 0;
        self.next_refit_ns = 0;
        self.change = Change::default();
    }

    /// The clock, every refit period, excited or not. A newly resolved
    /// offset moves every later target stamp: what the windows hold on
    /// the old stamps starts a new epoch, as after a confirmed change.
    pub(super) fn time_clock(&mut self) {
        let now = self.reference_window.newest_ns;
        if !self.window_cal.clock.enabled || now < self.next_clock_ns {
            return;
        }
        self.next_clock_ns = now + (self.cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
        let left = clock_offset(
            self.clock_tracks.0.make_contiguous(),
            self.clock_tracks.1.make_contiguous(),
            &self.window_cal.clock,
        );
        let Some(r) = left.filter(|r| r.applied) else { return };
        let total = ClockOffset {
            offset_s: self.st.clock.map_or(0.0, |c| c.offset_s) + r.offset_s,
            ..r
        };
        tracing::warn!(pair = %self.name, stamp_ns = now, offset_ms = total.offset_s * 1e3, std_ms = total.std_s * 1e3, "the target's clock is off: its stamps are corrected, those held too, from here on");
        // What the windows hold is re-stamped, not dropped: dropped, the
        // pair saw nothing for a window's length (51 s) after a correction.
        // Verdicts taken on the old stamps are not kept.
        let fix = |t: u64| shifted(t, r.offset_s);
        self.clock_tracks.1.iter_mut().for_each(|s| s.stamp_ns = fix(s.stamp_ns));
        self.monitor.restamp_target(fix);
        self.monitor.reset_suspicion();
        self.target_window.restamp(fix);
        self.st.clock = Some(total);
        self.change.forget();
    }
}
