//! `organflow compare` (issue #9).

/// Arguments of `organflow compare`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `organflow compare`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("organflow compare is not built yet (issue #9)")
}
