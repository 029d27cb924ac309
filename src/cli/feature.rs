//! `organflow feature` (issue #2).

/// Arguments of `organflow feature`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow feature`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow feature is not built yet (issue #2)")
}
