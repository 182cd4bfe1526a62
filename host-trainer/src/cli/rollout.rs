//! `bex rollout` (being written: see issue 2).
use anyhow::Result;

#[derive(clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> Result<()> {
    anyhow::bail!("bex rollout is not available yet")
}
