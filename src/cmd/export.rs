//! `selfcal export`: a result in a perception stack's file.

use super::prelude::*;

#[derive(Args)]
pub struct ExportArgs {
    /// Result JSON written by `calibrate`.
    result: PathBuf,
    /// The stack's file format.
    #[arg(long, value_enum)]
    format: selfcal::export::Format,
    /// Write here (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `selfcal export`: the result in the file a perception stack reads; a
/// result that did not converge is written too (its undetermined DoF carry
/// the deployed value), with a warning.
pub fn cmd_export(a: ExportArgs) -> Result<ExitCode> {
    let pairs = selfcal::export::read_result(&a.result)?;
    for p in pairs.iter().filter(|p| p.status != "converged") {
        eprintln!(
            "selfcal: warning: {} → {} is {}: its undetermined DoF carry the deployed value",
            p.parent, p.child, p.status
        );
    }
    let text = selfcal::export::render(&pairs, a.format);
    match &a.out {
        Some(path) => selfcal::store::write_atomic(path, text.as_bytes())?,
        None => {
            use std::io::Write as _;
            let mut o = std::io::stdout();
            if let Err(e) = o.write_all(text.as_bytes()) {
                if e.kind() != std::io::ErrorKind::BrokenPipe {
                    return Err(e.into());
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
