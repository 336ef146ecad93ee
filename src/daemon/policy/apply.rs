//! What a confirmed refit leads to: an apply (active mode), an alert, or
//! the suspicion dismissed.

use super::*;

impl PairPolicy<'_> {
    /// Active mode, a change confirmed: the epoch's estimate replaces what
    /// it is expected to know better (`confirm::applied_dofs`), as a new
    /// store version. DoF still undetermined since the change (x, y need a
    /// turn) are retried as the epoch grows, up to a full history.
    pub(super) fn apply(&mut self, r: &Refit, now: u64, from: u64) {
        let apply = crate::confirm::applied_dofs(&r.observable, &r.delta, &r.sd, &self.cov_deployed);
        let c = &mut self.change;
        // A retry writes a version only for a DoF still awaited: the others
        // ride along then, but alone they are the last apply's values moved
        // by the estimate's noise (the demo wrote a fifth version, z by
        // 0.1 mm, waiting for a y that the epoch determined and found unmoved).
        let writes_awaited = !c.partially_applied || apply.iter().any(|&i| c.pending_dofs[i]);
        if r.usable && !r.idx.is_empty() && apply.is_empty() {
            tracing::warn!(pair = %self.name, delta = ?r.delta, "the epoch's estimate is no better on any DoF it determined: kept as deployed");
            for &i in &r.idx {
                c.pending_dofs[i] = false;
            }
        } else if r.usable && !apply.is_empty() && writes_awaited {
            // Only what the data determined changes; the rest stays as deployed.
            let mut a = msg::pose_array(&self.deployed);
            let e = msg::pose_array(&r.res.extrinsic);
            for &i in &apply {
                a[i] = e[i];
            }
            let target_vehicle = self.info(self.reference).nominal.to_iso() * msg::array_pose(&a).to_iso();
            // Written optimistically: the adapter commits it (on top of
            // whatever the other pairs have deployed since) and reports
            // the version, or the refusal, which takes it back.
            self.undo = Some(Undo {
                deployed: self.deployed,
                deployed_sensors: self.deployed_sensors.clone(),
                change: self.change.clone(),
                last_alert_deployed: self.last_alert.as_ref().is_some_and(|l| l.deployed),
                suspect: self.monitor.is_suspect(),
            });
            let pose = PoseDeg::from_iso(&target_vehicle);
            self.actions.push(Action::Apply {
                reference: self.reference.name.clone(),
                target: self.target.name.clone(),
                pose,
                reason: format!("drift confirmed on {}", self.name),
            });
            self.deployed_sensors.insert(self.target.name.clone(), pose);
            self.deployed = self.t_ref_target(&self.deployed_sensors);
            tracing::warn!(pair = %self.name, dofs = ?apply, determined = ?r.idx, "applying a confirmed extrinsic");
            // A DoF found moved stays awaited until written: one
            // determined but looser than its change is not evidence that
            // it stayed (an x 3.8 cm off the deployed at σ 4.2 cm would
            // never be written).
            for &i in &apply {
                self.change.pending_dofs[i] = false;
            }
            if let Some(l) = &mut self.last_alert {
                l.deployed = true;
            }
        }
        let c = &mut self.change;
        let span = now.saturating_sub(from) as f64 * 1e-9;
        c.partially_applied = true;
        let awaited = c.pending_dofs.iter().any(|p| *p);
        if !awaited || span > self.cfg.monitor.history_s {
            if awaited {
                tracing::warn!(pair = %self.name, dofs = ?c.pending_dofs, "awaited since the change and not written (undetermined, or never expected nearer the truth): kept as deployed");
            }
            c.forget();
            self.monitor.reset_suspicion();
        }
    }

    /// A confirmation is the refinement agreeing with the motion test, or
    /// every refit that could see it over a whole history (`monitor.history_s`) seeing
    /// a drift on DoF the motion test does not cover (`confirm`). Two
    /// refits in a row were not enough: both held the same 20 s of a rear
    /// track sliding, and the road model read it as 0.19° of roll (a false
    /// alarm on a 10-minute drive, seed 7); a stretch like that leaves the
    /// history, a moved mount stays. Only a refit that determined the
    /// planar DoF the motion test suspects can dismiss it.
    pub(super) fn confirm_or_dismiss(&mut self, r: &Refit, d: &Decision, now: u64) {
        let history_ns = (self.cfg.monitor.history_s * 1e9) as u64;
        let confirmed = r.test.positive && (d.suspect || self.change.refits.held(now).is_some_and(|h| h >= history_ns));
        if confirmed {
            if !self.persists(r)
                || self
                    .last_alert
                    .as_ref()
                    .is_none_or(|l| now.saturating_sub(l.at_ns) as f64 * 1e-9 >= self.cfg.daemon.realert_period_s)
            {
                self.alert(r, now);
            }
        } else if d.suspect && !r.test.positive && [0, 1, 5].iter().all(|&i| r.observable[i]) {
            tracing::info!(pair = %self.name, "refinement dismissed the suspected drift");
            self.monitor.reset_suspicion();
            self.change.segment_from = None;
        }
    }

    /// The confirmed drift is the last alert's, not yet deployed: compared
    /// on the DoF both determined, each at both σ. A refit on a short
    /// segment alerts on yaw alone, or with a roll at σ 0.19°, and those
    /// are no value to compare a later refit's 0.02° against (the rear
    /// yawed 0.3°, shadow mode: a second alert 2 s after the first, on a
    /// pitch the first had not determined; in CI, one 29 s after it, on a
    /// roll the first had 0.14° off at σ 0.19°).
    pub(super) fn persists(&self, r: &Refit) -> bool {
        let (Some(last), Some(pose)) = (&self.last_alert, &self.st.last_alert_pose) else {
            return false;
        };
        if last.deployed {
            return false;
        }
        let dd = pose_delta(&r.res.extrinsic, pose);
        let both: Vec<usize> = r.idx.iter().copied().filter(|&i| last.determined[i]).collect();
        let d2: f64 = both
            .iter()
            .map(|&i| dd[i].powi(2) / (r.sd[i].powi(2) + last.sd[i].powi(2) + self.cov_deployed[i].powi(2)))
            .sum();
        d2 <= chi2_quantile(both.len().max(1), self.cfg.monitor.drift.false_alarm_rate)
    }

    /// Publishes a drift alert for a confirmed change and starts its epoch;
    /// active mode then waits to apply it.
    pub(super) fn alert(&mut self, r: &Refit, now: u64) {
        let c = &mut self.change;
        c.epoch_from = c.segment_from.unwrap_or(c.epoch_from);
        if self.cfg.daemon.mode == Mode::Active {
            c.pending_apply = true;
            c.partially_applied = false;
            // What the confirming refit found moved (2σ), and what it could
            // not see (a refit on the segment after the change point holds
            // yaw long before x and y), is waited for until the epoch's
            // estimate determines it.
            let moved = crate::confirm::moved(&r.delta, &r.var, &r.observable);
            c.pending_dofs = std::array::from_fn(|i| moved[i] || !r.observable[i]);
        } else {
            self.st.would_apply += 1;
            tracing::warn!(pair = %self.name, delta = ?r.delta, "shadow mode: would apply a confirmed extrinsic");
        }
        let (d2, thr, delta) = (r.test.statistic, r.test.threshold, r.delta);
        tracing::warn!(pair = %self.name, d2, thr, ?delta, observable = ?r.observable, "DRIFT ALERT");
        self.publish_alert(now, delta, msg::pose_array(&r.res.extrinsic), r.sd, r.observable, (d2, thr));
    }

    /// The alert message for a change `delta` (estimate `pose`, its σ `sd`,
    /// on the DoF `observable`), remembered as the last alert and queued.
    pub(super) fn publish_alert(
        &mut self,
        now: u64,
        delta: [f64; 6],
        pose: [f64; 6],
        sd: [f64; 6],
        observable: [bool; 6],
        (d2, thr): (f64, f64),
    ) {
        self.st.alerts += 1;
        self.st.last_alert_pose = Some(msg::array_pose(&pose));
        self.last_alert = Some(LastAlert {
            at_ns: now,
            determined: observable,
            sd,
            deployed: false,
        });
        let dofs = observable.iter().filter(|o| **o).count();
        let major = (0..6).any(|i| observable[i] && delta[i].abs() >= if i < 3 { 0.1 } else { 1.0 });
        self.actions.push(Action::Alert(msg::DriftAlert {
            version: msg::IPC_VERSION,
            severity: if major { msg::SEVERITY_MAJOR } else { msg::SEVERITY_DRIFT },
            stamp_ns: now,
            pair: self.name_bytes,
            delta,
            pose,
            std: sd,
            statistic: d2,
            threshold: thr,
            confidence: 1.0 - chi2_survival(dofs, d2),
            observable: msg::observable_bits(observable),
            mode: self.mode_code(),
            applied: 0,
            new_version: 0,
        }));
    }
}
