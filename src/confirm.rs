//! Confirmation of a drift from the daemon's refits alone: a change the
//! motion test cannot see (z, roll, pitch; x and y between turns) is
//! confirmed once every refit that could have seen it did, over a whole
//! history. A refit is a full calibration of the pair's recent data; its
//! test of the deployed extrinsic is a χ² on the DoF it determined.
//!
//! Why "could have seen it": a refit determines a changing set of DoF (the
//! road model flags pitch when the recent road is short or bumpy, x and y
//! wait for a turn), and a refit that flagged or loosely determined a
//! pitch change passes the deployed value: counted against the change, such
//! refits would restart the run each time and a knock would never be
//! confirmed. So a refit that did not determine the suspected change's
//! DoF, or determined them too loosely for the change to be significant,
//! is no evidence either way: it neither counts nor breaks the run (as
//! `DriftTest::conclusive` in the motion test).
//!
//! Once a change is confirmed, active mode writes the epoch's estimate
//! only on the DoF where it is expected nearer the truth than the
//! deployed value (`applied_dofs`).

use crate::handeye::drift::chi2_quantile;

/// One refit's test of the deployed extrinsic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefitTest {
    /// d² of the refit's Δ on the DoF it determined.
    pub statistic: f64,
    /// χ² threshold for that many DoF.
    pub threshold: f64,
    /// The test exceeds the threshold (and the refit was usable).
    pub positive: bool,
    /// The refit could have seen the suspected change (the last positive
    /// refit's Δ on the DoF it determined), or nothing is suspected and it
    /// determined some DoF.
    pub conclusive: bool,
}

/// The run of refits that saw a drift.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RefitRun {
    since: Option<u64>,
    /// Δ of the last positive refit, zero on the DoF it did not determine.
    suspected: Option<[f64; 6]>,
}

impl RefitRun {
    /// Tests a refit at `now` (ns): Δ = estimate − deployed per DoF (m, °;
    /// order x, y, z, roll, pitch, yaw), `var` the variance of each (the
    /// estimate's plus the deployed value's), on the DoF in `determined`.
    /// `usable`: the refit's status allows a verdict at all. Updates the run.
    pub fn test(
        &mut self,
        now: u64,
        delta: &[f64; 6],
        var: &[f64; 6],
        determined: &[bool; 6],
        usable: bool,
        false_alarm_rate: f64,
    ) -> RefitTest {
        let k = determined.iter().filter(|d| **d).count();
        let d2 = |v: &[f64; 6]| {
            (0..6)
                .filter(|&i| determined[i])
                .map(|i| v[i] * v[i] / var[i].max(1e-18))
                .sum::<f64>()
        };
        let statistic = d2(delta);
        let threshold = chi2_quantile(k.max(1), false_alarm_rate);
        let positive = usable && k > 0 && statistic > threshold;
        let conclusive = positive || (usable && k > 0 && self.suspected.as_ref().is_none_or(|c| d2(c) > threshold));
        if positive {
            self.since = self.since.or(Some(now));
            self.suspected = Some(std::array::from_fn(|i| if determined[i] { delta[i] } else { 0.0 }));
        } else if conclusive {
            self.reset();
        }
        RefitTest {
            statistic,
            threshold,
            positive,
            conclusive,
        }
    }

    /// How long (ns) the refits have seen a drift, as of `now`: from the
    /// first positive refit of the run.
    pub fn held(&self, now: u64) -> Option<u64> {
        self.since.map(|t0| now.saturating_sub(t0))
    }

    /// Forgets the run (a change was confirmed, or the deployed value
    /// changed under it).
    pub fn reset(&mut self) {
        *self = RefitRun::default();
    }
}

/// The DoF a change moved, by one refit: determined, and Δ beyond 2σ of
/// the difference (`var` as in [`RefitRun::test`]).
pub fn moved(delta: &[f64; 6], var: &[f64; 6], determined: &[bool; 6]) -> [bool; 6] {
    std::array::from_fn(|i| determined[i] && delta[i] * delta[i] > 4.0 * var[i])
}

/// Which DoF a confirmed change writes from the epoch's estimate: of those
/// it determined, the ones where the estimate is expected nearer the
/// truth than the deployed value. Writing leaves the estimate's error
/// (σ² = `sd`²); keeping leaves the change plus the deployed value's own
/// error, estimated by Δ² + `deployed_sd`². So a DoF is written when
/// Δ² + σ_d² > σ²: whenever the estimate is at least as certain as the
/// deployed value, and a looser one only when the change it sees is
/// larger than its σ. Writing every determined DoF moved a right x by
/// 13 mm on a roll knock (the epoch's x at σ 2.3 cm) that the monitor,
/// testing against the deployed σ at the window's, would not take back;
/// writing only what moved beyond 2σ left a 5 cm x change unwritten (Δ
/// 4.0 cm at σ 2.2 cm, every refit within 6 mm of the truth).
pub fn applied_dofs(determined: &[bool; 6], delta: &[f64; 6], sd: &[f64; 6], deployed_sd: &[f64; 6]) -> Vec<usize> {
    (0..6)
        .filter(|&i| determined[i] && delta[i] * delta[i] + deployed_sd[i] * deployed_sd[i] > sd[i] * sd[i])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The roll knock's first epoch (seed 5, rear rolled 0.5°): Δ x 13 mm
    /// at σ 2.3 cm, z and roll at their floors; and a 5 cm x change seen
    /// at Δ 4.0 cm, σ 2.2 cm.
    #[test]
    fn a_confirmed_change_writes_what_the_estimate_knows_better() {
        let deployed_sd = [0.005, 0.005, 0.005, 0.01, 0.01, 0.01];
        let sd = [0.023, 0.0015, 0.005, 0.02, 0.02, 0.011];
        let var: [f64; 6] = std::array::from_fn(|i| sd[i] * sd[i] + deployed_sd[i] * deployed_sd[i]);
        let delta = [0.013, 0.0014, 0.0003, 0.501, -0.0007, -0.0097];
        assert_eq!(moved(&delta, &var, &ALL), [false, false, false, true, false, false]);
        // Roll moved; y and z are known better than deployed; a loose x and
        // pitch that barely moved are not written; yaw is a toss-up, written.
        assert_eq!(applied_dofs(&ALL, &delta, &sd, &deployed_sd), vec![1, 2, 3, 5]);
        // A change larger than the estimate's σ is written, looser or not.
        let mut x_moved = delta;
        x_moved[0] = -0.040;
        let sd_x = [0.022, 0.0015, 0.005, 0.02, 0.02, 0.011];
        assert_eq!(applied_dofs(&ALL, &x_moved, &sd_x, &deployed_sd), vec![0, 1, 2, 3, 5]);
        // Nothing undetermined is written.
        assert_eq!(applied_dofs(&PLANAR, &x_moved, &sd_x, &deployed_sd), vec![0, 1, 5]);
    }

    const S: u64 = 1_000_000_000;
    const ALL: [bool; 6] = [true; 6];
    /// z, roll and pitch flagged (a short or bumpy road).
    const PLANAR: [bool; 6] = [true, true, false, false, false, true];
    /// σ 5 mm / 0.02°.
    const VAR: [f64; 6] = [2.5e-5, 2.5e-5, 2.5e-5, 4e-4, 4e-4, 4e-4];

    fn pitched(p: f64) -> [f64; 6] {
        [0.001, -0.001, 0.0, 0.005, p, 0.002]
    }

    #[test]
    fn refits_that_did_not_determine_the_change_neither_count_nor_break_the_run() {
        let mut run = RefitRun::default();
        let knock = pitched(0.5);
        assert!(run.test(0, &knock, &VAR, &ALL, true, 1e-3).positive);
        // Pitch flagged: the deployed value passes on what was determined.
        for k in 1..5 {
            let t = run.test(k * 10 * S, &knock, &VAR, &PLANAR, true, 1e-3);
            assert!(!t.positive && !t.conclusive, "{t:?}");
        }
        // Pitch determined, but 0.3° loose: 0.5° would not be significant.
        let loose = [2.5e-5, 2.5e-5, 2.5e-5, 4e-4, 0.09, 4e-4];
        assert!(!run.test(50 * S, &pitched(0.1), &loose, &ALL, true, 1e-3).conclusive);
        assert!(run.test(60 * S, &knock, &VAR, &ALL, true, 1e-3).positive);
        assert_eq!(run.held(60 * S), Some(60 * S));
        // A refit that could have seen it and did not ends the run.
        let t = run.test(70 * S, &pitched(0.0), &VAR, &ALL, true, 1e-3);
        assert!(!t.positive && t.conclusive);
        assert_eq!(run.held(70 * S), None);
        // Nothing suspected: any refit that determined something is a verdict.
        assert!(run.test(80 * S, &pitched(0.0), &VAR, &PLANAR, true, 1e-3).conclusive);
        assert!(!run.test(90 * S, &pitched(0.0), &VAR, &[false; 6], true, 1e-3).conclusive);
    }

    #[test]
    fn an_unusable_refit_is_no_evidence() {
        let mut run = RefitRun::default();
        assert!(run.test(0, &pitched(0.5), &VAR, &ALL, true, 1e-3).positive);
        let t = run.test(10 * S, &pitched(0.5), &VAR, &ALL, false, 1e-3);
        assert!(!t.positive && !t.conclusive);
        assert_eq!(run.held(10 * S), Some(10 * S));
        run.reset();
        assert_eq!(run.held(20 * S), None);
    }
}
