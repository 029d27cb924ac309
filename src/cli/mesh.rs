//! `organflow mesh` (issue #3).

/// Arguments of `organflow mesh`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow mesh`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow mesh is not built yet (issue #3)")
}
