//! `organflow track` (issue #4).

/// Arguments of `organflow track`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow track`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow track is not built yet (issue #4)")
}
