//! `organflow simulate` (issue #7).

/// Arguments of `organflow simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow simulate`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow simulate is not built yet (issue #7)")
}
