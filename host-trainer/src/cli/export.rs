//! `bex export`: a trained run -> one integer (int8 and wider) weights file for the robot, and its quantisation report.
use crate::config::{Sampler, SelectionArgs};
use crate::export::{
    Capacities, ExportOptions, export, float_policy_path, read_calibration, write_atomic,
};
use anyhow::{Context, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The training run's directory (runs/<name>).
    #[arg(long)]
    pub run: PathBuf,
    /// A checkpoint of the run to export (default: its latest).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The weights file to write (atomically), e.g. `hopper.bexq`; the float actor it was quantised
    /// from goes beside it with extension `.bexf` (for `firmware-sim --compare`).
    #[arg(long)]
    pub out: PathBuf,
    /// Calibrate activation scales on these observations (CSV: one observation per line)
    /// instead of the run's replay buffer, which then only provides held-out states.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Export only the actor: deterministic deployment (Mode::Mean), the smallest file.
    #[arg(long)]
    pub actor_only: bool,
    /// Selection parameters stored in the file (each defaults to the run's).
    #[command(flatten)]
    pub selection: SelectionArgs,
    /// How the robot makes each Gibbs draw: gumbel (the Gumbel-max race; on the same random
    /// numbers the int8 controller then draws what its float twin draws wherever their
    /// probabilities nearly agree) or inverse-cdf (the trainer's; a small change of one
    /// probability moves every later candidate's interval). Both draw the same distribution.
    #[arg(long, value_enum, default_value_t)]
    pub sampler: Sampler,
    /// Fail unless the model fits a controller with this observation capacity (const generic OBS).
    #[arg(long)]
    pub max_obs: Option<usize>,
    /// ... and this hidden-width capacity (HIDDEN).
    #[arg(long)]
    pub max_hidden: Option<usize>,
    /// ... and this many members (MEMBERS).
    #[arg(long)]
    pub max_members: Option<usize>,
    /// ... and this many candidates (CANDIDATES).
    #[arg(long)]
    pub max_candidates: Option<usize>,
    /// ... and this action capacity (ACTIONS).
    #[arg(long)]
    pub max_actions: Option<usize>,
    /// ... and a file of at most this many bytes (the flash you can spare).
    #[arg(long)]
    pub max_bytes: Option<usize>,
    /// Also write the report as JSON (atomically).
    #[arg(long)]
    pub report: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let float_out = float_policy_path(&args.out);
    anyhow::ensure!(
        float_out != args.out,
        "--out {}: .bexf is the float policy's extension; name the weights file e.g. model.bexq",
        args.out.display()
    );
    // Every output path first: a mistake in --report must not leave the .bexq written.
    for path in [&args.out, &float_out].into_iter().chain(&args.report) {
        crate::preflight::output_path(path)?;
    }
    let parts =
        crate::export::parts_from_run(&args.run, args.checkpoint.as_deref(), args.actor_only)?;
    let calibration = match &args.calibration {
        Some(path) => Some(read_calibration(path, parts.actor.obs_dim())?),
        None => None,
    };
    let options = ExportOptions {
        calibration,
        actor_only: args.actor_only,
        selection: args.selection,
        sampler: args.sampler,
        capacities: Capacities {
            obs: args.max_obs,
            hidden: args.max_hidden,
            members: args.max_members,
            candidates: args.max_candidates,
            actions: args.max_actions,
            bytes: args.max_bytes,
        },
    };
    let exported = export(&parts, &options)?;
    let report = args
        .report
        .as_ref()
        .map(|path| serde_json::to_vec_pretty(&exported).map(|json| (path, json)))
        .transpose()?;
    write_atomic(&args.out, &exported.bytes)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    write_atomic(&float_out, &exported.float_policy.to_bytes())
        .with_context(|| format!("cannot write {}", float_out.display()))?;
    if let Some((path, json)) = report {
        write_atomic(path, &json).with_context(|| format!("cannot write {}", path.display()))?;
    }
    println!("{exported}");
    for warning in exported.warnings() {
        eprintln!("WARNING: {warning}");
    }
    println!(
        "wrote {} and its float policy {}",
        args.out.display(),
        float_out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Overrides, Selection};
    use clap::Parser;

    #[derive(Parser)]
    struct Export {
        #[command(flatten)]
        args: Args,
    }

    #[derive(Parser)]
    struct Train {
        #[command(flatten)]
        overrides: Overrides,
    }

    #[test]
    fn export_and_train_take_the_same_selection_flags() {
        let flags = [
            "--candidates",
            "8",
            "--gibbs-temperature",
            "0.5",
            "--selection",
            "authors",
        ];
        let export = Export::try_parse_from(
            ["bex", "--run", "r", "--out", "m.bexq"]
                .into_iter()
                .chain(flags),
        )
        .unwrap();
        let train = Train::try_parse_from(["bex"].into_iter().chain(flags)).unwrap();
        for selection in [&export.args.selection, &train.overrides.selection] {
            assert_eq!(
                (
                    selection.candidates,
                    selection.gibbs_temperature,
                    selection.selection
                ),
                (Some(8), Some(0.5), Some(Selection::Authors))
            );
        }
    }
}
