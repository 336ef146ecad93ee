//! `selfcal report`: a calibration as one HTML page to look at.

use super::prelude::*;
use selfcal::recording::Recording;

#[derive(Args)]
pub struct ReportArgs {
    /// The recording that was calibrated.
    recording: PathBuf,
    /// Result JSON written by `calibrate`.
    result: PathBuf,
    /// The HTML file to write.
    #[arg(long)]
    out: PathBuf,
    /// Configuration file (default: built-in defaults, as config/selfcal.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A daemon's calibration store: add its versions and counters.
    #[arg(long)]
    store: Option<PathBuf>,
}

/// `selfcal report`: tracks the recording again (the figures need the
/// trajectories and scans, which a result file does not carry) and writes
/// one self-contained HTML file with SVG figures.
pub fn cmd_report(a: ReportArgs) -> Result<ExitCode> {
    let rec = Recording::open(&a.recording)?;
    let cfg = load_config(&a.config)?;
    let scans: usize = rec.scans.iter().map(|s| s.len()).sum();
    let bar = progress_bar(scans as u64, "tracking");
    let progress = |f: f64| bar.set_position((f * scans as f64).round() as u64);
    let html = selfcal::report::report(&rec, &a.result, a.store.as_deref(), &cfg.calibration, &progress)?;
    bar.finish_and_clear();
    selfcal::store::write_atomic(&a.out, html.as_bytes())?;
    out!("wrote {} ({} kB)", a.out.display(), html.len() / 1000);
    Ok(ExitCode::SUCCESS)
}
