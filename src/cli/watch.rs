//! `organflow watch` (issue #6).

/// Arguments of `organflow watch`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow watch`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow watch is not built yet (issue #6)")
}
