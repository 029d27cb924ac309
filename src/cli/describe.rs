//! `organflow describe` (issue #5).

/// Arguments of `organflow describe`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow describe`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow describe is not built yet (issue #5)")
}
