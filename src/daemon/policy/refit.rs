//! From a monitor decision to a refit: the change point, the refit on the
//! data after it, and the sequential test's sudden alarms.

use super::*;

impl PairPolicy<'_> {
    /// The planar extrinsic under test lives in levelled frames: re-level
    /// it with the grounds seen so far.
    pub(super) fn relevel(&mut self) {
        // Every step: the fits are summarized where they are held, not copied.
        let (dr, dt) = self.monitor.distances();
        let gr = summarize(self.reference_window.ground_fits(), dr).unwrap_or_else(|| nominal_ground(&self.info(self.reference).nominal));
        let gt = summarize(self.target_window.ground_fits(), dt).unwrap_or_else(|| nominal_ground(&self.info(self.target).nominal));
        self.monitor.set_deployed(planar_of(&self.deployed.to_iso(), &gr, &gt));
    }

    /// One decision of the motion monitor: change point, refit when due,
    /// then apply, confirm or dismiss.
    pub(super) fn decide(&mut self, d: &Decision) {
        self.st.decisions += 1;
        // A window that could not have seen a drift (standing, or a
        // suspicion about DoF it did not determine) agrees with nothing.
        if !d.test.positive && d.test.conclusive {
            self.st.agreements += 1;
        }
        self.last_test = Some((d.test.statistic, d.test.threshold));
        let now = d.stamp_ns;
        self.place_change_point(d);
        let from = self.estimate_from(d.suspect);
        let excited = d.test.window.excitation.observable.iter().all(|o| *o);
        if !(excited && self.refit_due(now, from, d.suspect)) {
            return;
        }
        self.next_refit_ns = now + (self.cfg.daemon.refit_period_s.max(1.0) * 1e9) as u64;
        self.st.refinements += 1;
        if let Some(r) = self.refit(now, from, d.suspect) {
            if self.change.pending_apply {
                self.apply(&r, now, from);
            } else {
                self.confirm_or_dismiss(&r, d, now);
            }
            self.st.estimate = Some(SavedEstimate {
                pose: r.res.extrinsic,
                std: r.res.std,
                status: r.res.status,
            });
            self.estimate = Some(Verdict {
                pose: r.res.extrinsic,
                std: r.res.std,
                status: r.res.status,
                observable: r.observable,
                planar_cov: r.res.details.planar_covariance,
            });
        }
        release_heap();
    }

    /// The sequential test found a change: it is alerted at once, on the
    /// DoF the data after it determined, and suspected from its change
    /// time on. The refits then estimate it on what followed the change
    /// (and, in active mode, apply it); a refit that determined x, y and
    /// yaw and saw no drift dismisses it.
    pub(super) fn sudden_change(&mut self, a: &ChangeAlarm) {
        if self.change.pending_apply {
            return;
        }
        self.monitor.suspect_change(a.delta);
        self.st.suspect = true;
        self.change.segment_from = Some(a.change_ns.max(self.change.epoch_from));
        let recent = self
            .last_alert
            .as_ref()
            .is_some_and(|l| !l.deployed && a.stamp_ns.saturating_sub(l.at_ns) as f64 * 1e-9 < self.cfg.daemon.realert_period_s);
        tracing::warn!(
            pair = %self.name, stamp_ns = a.stamp_ns, change_ns = a.change_ns,
            d2 = format!("{:.1}", a.statistic), threshold = format!("{:.1}", a.threshold),
            dx = a.delta[0], dy = a.delta[1], dyaw_deg = a.delta[2].to_degrees(), determined = ?a.determined,
            "sequential test: a change of the planar extrinsic"
        );
        if recent {
            return;
        }
        // Planar (x, y, yaw) onto (x, y, z, roll, pitch, yaw): the levelled
        // frames' planar DoF are the extrinsic's own to first order.
        const PLANAR: [usize; 3] = [0, 1, 5];
        let mut delta = [0.0; 6];
        let mut sd = self.cov_deployed;
        let mut observable = [false; 6];
        for (k, &i) in PLANAR.iter().enumerate() {
            let angle = if k == 2 { f64::to_degrees } else { |v: f64| v };
            if a.determined[k] {
                delta[i] = angle(a.delta[k]);
                sd[i] = angle(a.sigma[k]);
                observable[i] = true;
            }
        }
        let mut pose = msg::pose_array(&self.deployed);
        for i in 0..6 {
            pose[i] += delta[i];
        }
        if self.cfg.daemon.mode == Mode::Active {
            let c = &mut self.change;
            c.epoch_from = c.segment_from.unwrap_or(c.epoch_from);
            c.pending_apply = true;
            c.partially_applied = false;
            // Every DoF waits for the epoch's estimate: the alert's are moved,
            // the others unseen so far.
            c.pending_dofs = [true; 6];
        } else {
            self.st.would_apply += 1;
        }
        self.publish_alert(a.stamp_ns, delta, pose, sd, observable, (a.statistic, a.threshold));
    }

    /// Change point: the window before the first positive test may
    /// predate the change, so a value to deploy is estimated only on what
    /// follows it (detection may use the whole, blended window). Only a
    /// conclusive negative drops it: a window that saw nothing between two
    /// positives is no evidence the change went away.
    pub(super) fn place_change_point(&mut self, d: &Decision) {
        let c = &mut self.change;
        if d.test.positive && c.segment_from.is_none() {
            let margin_ns = (self.cfg.daemon.change_margin_s.max(0.0) * 1e9) as u64;
            c.segment_from = Some(if self.st.decisions == 1 {
                0
            } else {
                d.stamp_ns.saturating_sub(margin_ns)
            });
        } else if !d.test.positive && d.test.conclusive && !d.suspect && !c.pending_apply {
            c.segment_from = None;
        }
    }

    /// Where a refit's data begin. Estimates use the current epoch only. A
    /// suspected change is tested on what followed its change point: a
    /// window straddling it blends the two mounts and is no test of either
    /// (one holding mostly the old mount passes it, and would dismiss the
    /// suspicion). A short segment
    /// determines yaw at once and x, y once it holds a turn; what it did
    /// not determine neither confirms nor dismisses.
    pub(super) fn estimate_from(&self, suspect: bool) -> u64 {
        let c = &self.change;
        match c.segment_from {
            Some(s) if suspect && !c.pending_apply => s.max(c.epoch_from),
            _ => c.epoch_from,
        }
    }

    /// A refit is due every refit period, on every decision while a drift
    /// is suspected, and, for a change being applied, once the data since
    /// the change span `min_apply_s` (then every refit period for the DoF
    /// still awaited).
    pub(super) fn refit_due(&self, now: u64, from: u64, suspect: bool) -> bool {
        let c = &self.change;
        if !c.pending_apply {
            return suspect || now >= self.next_refit_ns;
        }
        let first = self.monitor.oldest_reference_ns().unwrap_or(now);
        let min_apply_ns = (self.cfg.daemon.min_apply_s.max(1.0) * 1e9) as u64;
        now.saturating_sub(from.max(first)) >= min_apply_ns && (!c.partially_applied || now >= self.next_refit_ns)
    }

    /// The pair stage on the window from `from`, tested against the
    /// deployed value. None when the estimate failed (too little data).
    pub(super) fn refit(&mut self, now: u64, from: u64, suspect: bool) -> Option<Refit> {
        let (hr, ht) = self.monitor.histories();
        let cut = |v: &[TrajSample]| v.iter().filter(|s| s.stamp_ns >= from).copied().collect::<Vec<_>>();
        let (r, t) = (self.reference_window.data(cut(&hr), from), self.target_window.data(cut(&ht), from));
        let res = match calibrate_pair(
            &self.info(self.reference),
            &self.info(self.target),
            &r,
            &t,
            &self.window_cal,
            Method::Full,
        ) {
            Ok(res) => res,
            Err(e) => {
                tracing::debug!(pair = %self.name, "window estimate failed: {e}");
                return None;
            }
        };
        let o = res.details.observable;
        let observable = [o.x, o.y, o.z, o.roll, o.pitch, o.yaw];
        let delta = pose_delta(&res.extrinsic, &self.deployed);
        // The vertical on the data's σ: a sensor's elevation bias is in the
        // deployed value as in this estimate when both came through the
        // same sensors, and an external calibration's is its
        // `deployed_sigma_*`.
        let (s, [vz, vr, vp]) = (&res.std, res.details.vertical_data_sigma);
        let sd = [s.x, s.y, vz, vr, vp, s.yaw_deg];
        let idx: Vec<usize> = (0..6).filter(|&i| observable[i]).collect();
        let usable = matches!(res.status, Status::Converged | Status::InsufficientExcitation);
        let var: [f64; 6] = std::array::from_fn(|i| sd[i].powi(2) + self.cov_deployed[i].powi(2));
        // (While a confirmed change is being applied the run is moot; it is
        // reset once the apply is done.)
        let test = self
            .change
            .refits
            .test(now, &delta, &var, &observable, usable, self.cfg.monitor.drift.false_alarm_rate);
        let e = &res.extrinsic;
        tracing::info!(
            pair = %self.name, stamp_ns = now, suspect, pending_apply = self.change.pending_apply,
            d2 = format!("{:.1}", test.statistic), threshold = format!("{:.1}", test.threshold),
            conclusive = test.conclusive, status = ?res.status, x = e.x, y = e.y,
            z = e.z, roll = e.roll_deg, pitch = e.pitch_deg, yaw = e.yaw_deg,
            std = ?sd.map(|v| (v * 1e4).round() / 1e4), ?observable,
            clock_ms = ?res.details.clock_offset.map(|c| (format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3), c.applied)),
            corrected_ms = self.st.clock.map(|c| format!("{:+.1} ± {:.1}", c.offset_s * 1e3, c.std_s * 1e3)),
            "window estimate"
        );
        Some(Refit {
            res,
            observable,
            idx,
            delta,
            sd,
            var,
            usable,
            test,
        })
    }
}
