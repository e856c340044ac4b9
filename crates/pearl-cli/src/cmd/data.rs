//! `pearl data ...`: dataset statistics, contact sheets, the small preset's tokenizer.

use anyhow::Result;
use pearl_data::{LeRobotDataset, QuantileMode};
use std::path::PathBuf;

#[derive(clap::Subcommand, Debug, Clone)]
pub enum DataCmd {
    /// Episodes, frames, fps, features and per-feature statistics of a LeRobot v3 dataset.
    Stats {
        dir: PathBuf,
        /// Print JSON: {"episodes","frames","fps","features","stats"}.
        #[arg(long)]
        json: bool,
        /// `lerobot` (per-episode quantiles averaged, as stats.json) or `global` (pooled).
        #[arg(long, default_value = "lerobot")]
        quantiles: String,
        /// Also write OFT's dataset_statistics.json here (global quantiles).
        #[arg(long)]
        oft: Option<PathBuf>,
        #[arg(long, default_value = "action")]
        action_key: String,
        #[arg(long, default_value = "observation.state")]
        state_key: String,
        /// Action mask for OFT's file, e.g. `1,1,1,1,1,1,0` (default: 6 x true + false for
        /// 7-D actions, all true otherwise).
        #[arg(long)]
        mask: Option<String>,
    },
    /// Contact sheet of an episode's frames with its instruction and action curves.
    Inspect {
        dir: PathBuf,
        #[arg(long)]
        episode: usize,
        #[arg(long)]
        out: PathBuf,
        /// Frames per camera row.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        #[arg(long, default_value = "action")]
        action_key: String,
    },
    /// Build the small preset's word-level tokenizer.json from the dataset's task strings.
    Tokenizer {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(cmd: DataCmd) -> Result<()> {
    match cmd {
        DataCmd::Stats {
            dir,
            json,
            quantiles,
            oft,
            action_key,
            state_key,
            mask,
        } => {
            let mode: QuantileMode = quantiles.parse()?;
            let ds = LeRobotDataset::open(&dir)?;
            let summary = pearl_data::summary_json(&ds, mode)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "{}: {} episodes, {} frames, {} fps",
                    dir.display(),
                    ds.num_episodes(),
                    ds.num_frames(),
                    ds.fps()
                );
                for (k, f) in ds.features() {
                    println!("  {k}: {} {:?}", f.dtype, f.shape);
                }
            }
            if let Some(path) = oft {
                let mask = mask
                    .as_deref()
                    .map(pearl_data::parse_action_mask)
                    .transpose()?;
                pearl_data::write_oft_statistics(&ds, &path, &action_key, &state_key, mask)?;
            }
            Ok(())
        }
        DataCmd::Inspect {
            dir,
            episode,
            out,
            frames,
            action_key,
        } => {
            let ds = LeRobotDataset::open(&dir)?;
            let sheet =
                pearl_data::inspect::contact_sheet(&ds, episode, &action_key, frames, &out)?;
            println!(
                "wrote {} ({}x{}, {} frames x {} cameras{})",
                out.display(),
                sheet.width,
                sheet.height,
                sheet.frames_shown,
                sheet.cameras.len(),
                if sheet.text_drawn {
                    ""
                } else {
                    ", no font: drawn without text"
                }
            );
            Ok(())
        }
        DataCmd::Tokenizer { dir, out } => {
            let ds = LeRobotDataset::open(&dir)?;
            let tok = pearl_data::tokenize::build_word_level(
                ds.tasks(),
                pearl_data::tokenize::OPENVLA_PROMPT,
                &out,
            )?;
            println!(
                "wrote {} ({} tokens)",
                out.display(),
                tok.get_vocab_size(true)
            );
            Ok(())
        }
    }
}
