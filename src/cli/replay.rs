//! `organflow replay` (issue #6).

/// Arguments of `organflow replay`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow replay`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow replay is not built yet (issue #6)")
}
