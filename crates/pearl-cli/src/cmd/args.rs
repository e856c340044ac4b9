//! Flag groups several commands share.

use std::path::PathBuf;

use clap::Args;
use pearl_train::stages::RunSettings;

/// `--device`, on every command that runs a model.
#[derive(Args, Clone, Debug)]
pub struct DeviceArg {
    /// `cpu`, `cuda` / `cuda:N` (needs the `cuda` build feature) or `metal` / `metal:N`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

impl DeviceArg {
    pub fn device(&self) -> anyhow::Result<candle_core::Device> {
        pearl_nn::device::parse_device(&self.device)
    }
}

/// The flags of every training command. The cadences' defaults are the supervised stages';
/// `rl` and `train-reward` set their own (`mut_arg` on their argument structs).
#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    /// Run directory (metrics.jsonl, checkpoint/, plots; `train-reward` also writes the
    /// finished scorer.safetensors and scorer_config.json that `pearl rl --scorer
    /// learned:RUN_DIR` reads).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the checkpoint of this run directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 10)]
    pub log_every: u64,
    #[arg(long, default_value_t = 500)]
    pub ckpt_every: u64,
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl RunArgs {
    /// A run of `steps` optimizer steps with these flags (data-loading threads: the default).
    pub fn settings(&self, steps: u64) -> anyhow::Result<RunSettings> {
        Ok(RunSettings {
            resume: self.resume.clone(),
            seed: self.seed,
            log_every: self.log_every,
            ckpt_every: self.ckpt_every,
            val_every: self.val_every,
            device: self.device.device()?,
            ..RunSettings::new(self.out.clone(), steps)
        })
    }
}

/// [`RunArgs`] and `--workers`: the training commands on a LeRobot loader (`train*`, `rl`).
#[derive(Args, Clone, Debug)]
pub struct LoaderRunArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Data-loading threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
}

impl LoaderRunArgs {
    /// A run of `steps` optimizer steps with these flags.
    pub fn settings(&self, steps: u64) -> anyhow::Result<RunSettings> {
        Ok(RunSettings {
            workers: self.workers,
            ..self.run.settings(steps)?
        })
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use crate::{Cli, Command};

    fn parse(args: &str) -> Command {
        Cli::try_parse_from(args.split_whitespace())
            .unwrap_or_else(|e| panic!("`{args}`: {e}"))
            .command
    }

    /// Each training command's own default cadences.
    #[test]
    fn run_flag_defaults_per_command() {
        let cadence = |r: &super::RunArgs| (r.log_every, r.ckpt_every, r.val_every);
        match parse("pearl train --dataset d --steps 1 --out o") {
            Command::Train(a) => assert_eq!(cadence(&a.common.run.run), (10, 500, 100)),
            _ => unreachable!(),
        }
        match parse("pearl rl --checkpoint c --dataset d --steps 1 --out o --scorer s") {
            Command::Rl(a) => assert_eq!(cadence(&a.run.run), (5, 50, 50)),
            _ => unreachable!(),
        }
        match parse("pearl train-reward --dataset d --out o") {
            Command::TrainReward(a) => {
                assert_eq!(cadence(&a.run), (10, 100, 100));
                assert_eq!(a.steps, 300);
            }
            _ => unreachable!(),
        }
        match parse(
            "pearl rl --checkpoint c --dataset d --steps 1 --out o --scorer s --log-every 7",
        ) {
            Command::Rl(a) => assert_eq!((a.run.run.log_every, a.run.workers), (7, 2)),
            _ => unreachable!(),
        }
    }

    /// `--device` on every command that runs a model, `cpu` by default; a bad name is an error
    /// of the command, not of the parse.
    #[test]
    fn device_flag_everywhere() {
        for cmd in [
            "pearl serve --random-init",
            "pearl eval --random-init --sim metaworld --tasks t --out o",
            "pearl act",
            "pearl bench",
            "pearl train-vae --dataset d --steps 1 --out o",
            "pearl train-wm --dataset d --steps 1 --out o --vae v",
            "pearl train --dataset d --steps 1 --out o",
            "pearl rl --checkpoint c --dataset d --steps 1 --out o --scorer s",
            "pearl rl-score --checkpoint c --dataset d --scorer s",
            "pearl wm-eval --world-model w --dataset d",
            "pearl train-reward --dataset d --out o",
        ] {
            parse(cmd);
            parse(&format!("{cmd} --device cuda:1"));
        }
        match parse("pearl act --device tpu") {
            Command::Act(a) => {
                let e = a.policy.device.device().unwrap_err().to_string();
                assert!(e.contains("unknown device `tpu`"), "{e}");
            }
            _ => unreachable!(),
        }
    }
}
