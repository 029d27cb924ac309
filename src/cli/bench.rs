//! `organflow bench` (issue #6).

/// Arguments of `organflow bench`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow bench`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow bench is not built yet (issue #6)")
}
