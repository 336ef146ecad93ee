//! `selfcal eval`: a result against the recording's ground truth.

use super::prelude::*;
use anyhow::bail;
use selfcal::geometry::PoseDeg;
use selfcal::recording::Recording;

#[derive(Args)]
pub struct EvalArgs {
    /// Recording directory (with ground_truth.toml).
    recording: PathBuf,
    /// Result JSON written by `calibrate`.
    result: PathBuf,
    /// Control points for the projection error.
    #[arg(long, default_value_t = 40_000)]
    control_points: usize,
}

/// `selfcal eval`: per-DoF, planar and backward–forward projection errors.
pub fn cmd_eval(a: EvalArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let gt = rec
        .ground_truth()?
        .ok_or_else(|| selfcal::error::Error::Input(format!("{} has no ground_truth.toml", a.recording.display())))?;
    let text = std::fs::read_to_string(&a.result).with_context(|| format!("reading {}", a.result.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
    let items: Vec<serde_json::Value> = match v {
        serde_json::Value::Array(a) => a,
        o => vec![o],
    };
    let ri = rec.meta.sensor_index(&rec.meta.reference).unwrap_or(0);
    let control = selfcal::eval::control_points(&rec, ri, a.control_points)?;
    for it in items {
        let get = |k: &str| {
            it.get(k)
                .cloned()
                .ok_or_else(|| selfcal::error::Error::format(&a.result, format!("missing {k:?}")))
        };
        let target: String = serde_json::from_value(get("target")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let reference: String =
            serde_json::from_value(get("reference")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let est: PoseDeg =
            serde_json::from_value(get("extrinsic")?).map_err(|e| selfcal::error::Error::format(&a.result, e.to_string()))?;
        let status = get("status")?;
        // Truth at the end of the drive: a mid-drive change is what the result should have found.
        let last = rec.scans[ri].last().map_or(0, |s| s.stamp_ns);
        let (Some(gr), Some(gtt)) = (gt.extrinsic_at(&reference, last), gt.extrinsic_at(&target, last)) else {
            bail!(selfcal::error::Error::Input(format!(
                "ground truth lacks {reference:?} or {target:?}"
            )));
        };
        let truth = gr.to_iso().inverse() * gtt.to_iso();
        let e = selfcal::eval::calibration_errors(&est.to_iso(), &truth, &control);
        out!("{reference} → {target} (status {status}):");
        out!(
            "  error x {:+.4} m  y {:+.4} m  z {:+.4} m  roll {:+.4}°  pitch {:+.4}°  yaw {:+.4}°",
            e.delta.x,
            e.delta.y,
            e.delta.z,
            e.delta.roll_deg,
            e.delta.pitch_deg,
            e.delta.yaw_deg
        );
        out!(
            "  planar {:.4} m; backward-forward projection {:.4} m over {} control points, {:.4} m at 100 m",
            e.planar_m,
            e.projection_m,
            e.control_points,
            e.projection_100m_m
        );
    }
    Ok(ExitCode::SUCCESS)
}
