//! `organflow serve` (issue #8).

/// Arguments of `organflow serve`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow serve`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow serve is not built yet (issue #8)")
}
