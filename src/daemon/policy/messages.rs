//! The estimate message the pair publishes, from the last refit.

use super::*;

impl PairPolicy<'_> {
    pub(super) fn mode_code(&self) -> u32 {
        if self.cfg.daemon.mode == Mode::Active {
            msg::MODE_ACTIVE
        } else {
            msg::MODE_SHADOW
        }
    }

    /// The estimate message: the last refit's estimate, or the deployed
    /// value at its σ before there is one.
    pub fn estimate_message(&self, reference: msg::SensorCounters, target: msg::SensorCounters) -> msg::ExtrinsicEstimate {
        let (pose, std, status, source, observable, planar_cov) = match &self.estimate {
            Some(v) => (
                v.pose,
                v.std,
                status_code(v.status),
                msg::SOURCE_REFINED,
                msg::observable_bits(v.observable),
                Some(v.planar_cov),
            ),
            None => (
                self.deployed,
                msg::array_pose(&self.cov_deployed),
                msg::STATUS_DEPLOYED,
                msg::SOURCE_DEPLOYED,
                0,
                None,
            ),
        };
        let sd = msg::pose_array(&std);
        let mut covariance = [0.0; 36];
        for i in 0..6 {
            covariance[i * 7] = sd[i] * sd[i];
        }
        // The estimate's planar block keeps its x–y–yaw correlations
        // (indices 0, 1, 5 of x y z roll pitch yaw); the vertical DoF
        // come from independent ground fits and stay diagonal.
        if let Some(c) = planar_cov {
            const IDX: [usize; 3] = [0, 1, 5];
            for (a, &i) in IDX.iter().enumerate() {
                for (b, &j) in IDX.iter().enumerate() {
                    covariance[i * 6 + j] = c[a][b];
                }
            }
        }
        let (statistic, threshold) = self.last_test.unwrap_or((0.0, 0.0));
        msg::ExtrinsicEstimate {
            version: msg::IPC_VERSION,
            status,
            stamp_ns: self.reference_window.newest_ns.max(self.target_window.newest_ns),
            pair: self.name_bytes,
            pose: msg::pose_array(&pose),
            covariance,
            observable,
            source,
            mode: self.mode_code(),
            deployed_version: self.deployed_version,
            deployed: msg::pose_array(&self.deployed),
            statistic,
            threshold,
            reference,
            target,
            decisions: self.st.decisions,
            agreements: self.st.agreements,
            refinements: self.st.refinements,
            alerts: self.st.alerts,
        }
    }
}
