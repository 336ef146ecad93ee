//! `selfcal calibrate`: every sensor of a recording against the reference.

use super::prelude::*;
use selfcal::recording::Recording;

#[derive(Args)]
pub struct CalibrateArgs {
    /// Recording directory.
    recording: PathBuf,
    /// Result JSON (one object per target; a single object for two sensors).
    #[arg(long)]
    out: PathBuf,
    /// Estimator for the planar part.
    #[arg(long, value_enum, default_value_t = selfcal::calibrate::Method::Full)]
    method: selfcal::calibrate::Method,
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// `selfcal calibrate`: the offline pipeline over a recording. Exits 0 when
/// every result converged and 4 when a result was written with another
/// status, so scripts cannot mistake an honest "don't know" for an answer.
pub fn cmd_calibrate(a: CalibrateArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let t0 = std::time::Instant::now();
    let cfg = load_config(&a.config)?;
    let scans: usize = rec.scans.iter().map(|s| s.len()).sum();
    let bar = progress_bar(scans as u64, "tracking");
    let progress = |f: f64| bar.set_position((f * scans as f64).round() as u64);
    let results = selfcal::calibrate::calibrate(&rec, &cfg.calibration, a.method, &progress)?;
    bar.finish_and_clear();
    let json = if results.len() == 1 {
        serde_json::to_string_pretty(&results[0])?
    } else {
        serde_json::to_string_pretty(&results)?
    };
    std::fs::write(&a.out, json + "\n").with_context(|| format!("writing {}", a.out.display()))?;
    results.iter().for_each(print_result);
    out!("wrote {} in {:.1} s", a.out.display(), t0.elapsed().as_secs_f64());
    let all = results.iter().all(|r| r.status == selfcal::calibrate::Status::Converged);
    Ok(if all {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(exit::NOT_CONVERGED)
    })
}

/// One result, as a person reads it: the estimate with its σ, what was
/// determined, and what it was made of.
fn print_result(r: &selfcal::calibrate::CalibrationResult) {
    let (e, s) = (&r.extrinsic, &r.std);
    out!("{} → {}  [{:?}]  status: {:?}", r.reference, r.target, r.details.method, r.status);
    out!(
        "  x {:>9.4} ± {:.4} m    y {:>9.4} ± {:.4} m    z {:>9.4} ± {:.4} m",
        e.x,
        s.x,
        e.y,
        s.y,
        e.z,
        s.z
    );
    out!(
        "  roll {:>7.3} ± {:.3}°   pitch {:>7.3} ± {:.3}°   yaw {:>8.3} ± {:.3}°",
        e.roll_deg,
        s.roll_deg,
        e.pitch_deg,
        s.pitch_deg,
        e.yaw_deg,
        s.yaw_deg
    );
    let o = &r.details.observable;
    out!(
        "  observable: x {} y {} yaw {} | z {} roll {} pitch {}   refinement: {} ({} scans)",
        o.x,
        o.y,
        o.yaw,
        o.z,
        o.roll,
        o.pitch,
        r.details.refinement,
        r.details.refine_scans
    );
    print_details(r);
}

/// What a result was made of: the two estimates `full` combines (planar,
/// levelled frames), the clock, the excitation and the pairs.
fn print_details(r: &selfcal::calibrate::CalibrationResult) {
    for (what, e) in [
        ("hand-eye", &r.details.handeye_estimate),
        ("refinement", &r.details.refinement_estimate),
    ] {
        if let Some(e) = e {
            out!(
                "  {what:>10}: x {:.4} ± {:.4} m  y {:.4} ± {:.4} m  yaw {:.3} ± {:.3}°",
                e.x,
                e.std_x,
                e.y,
                e.std_y,
                e.yaw_deg,
                e.std_yaw_deg
            );
        }
    }
    if let Some(c) = &r.details.clock_offset {
        out!(
            "  clock: {}'s stamps {:+.1} ± {:.1} ms against {}'s ({} yaw increments){}",
            r.target,
            c.offset_s * 1e3,
            c.std_s * 1e3,
            r.reference,
            c.samples,
            if c.applied { ", corrected" } else { "" }
        );
    }
    if let Some(x) = &r.details.excitation {
        out!(
            "  excitation: yaw spread {:.1}°, {} left / {} right turns, λmin {:.3e}, κ {:.1}",
            x.yaw_spread_deg,
            x.left_turns,
            x.right_turns,
            x.lambda_min,
            x.condition
        );
    }
    out!(
        "  pairs {} ({} rejected by the rotation gate, {} by the length gate, {} beyond a car's grip, {} unregistered)",
        r.details.pairs.pairs,
        r.details.pairs.rotation_rejected,
        r.details.pairs.length_rejected,
        r.details.pairs.implausible,
        r.details.pairs.unregistered
    );
}
