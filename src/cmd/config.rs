//! `selfcal config`: the effective configuration.

use super::prelude::*;

#[derive(Args)]
pub struct ConfigArgs {
    /// A config file to validate (default: print the built-in defaults).
    path: Option<PathBuf>,
}

/// `selfcal config`: what the daemon and the offline commands will use.
pub fn cmd_config(a: ConfigArgs) -> Result<ExitCode> {
    let c = match &a.path {
        Some(p) => selfcal::config::Config::load(p)?,
        None => selfcal::config::Config::default(),
    };
    out!("{}", toml::to_string(&c)?.trim_end());
    Ok(ExitCode::SUCCESS)
}
