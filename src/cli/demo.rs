//! `organflow demo` (issue #7).

/// Arguments of `organflow demo`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow demo`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow demo is not built yet (issue #7)")
}
