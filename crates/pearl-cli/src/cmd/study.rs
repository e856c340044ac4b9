//! `pearl study`: the ablation study of a `study.json` (`pearl_train::study`).

use std::path::PathBuf;

use clap::Args;

#[derive(Args)]
pub struct StudyArgs {
    /// The study: dataset, world model, recipe, evaluation and arms (see docs/study.md;
    /// `configs/study_metaworld.json` is the paper's ablations on the quickstart's tasks).
    #[arg(long)]
    pub config: PathBuf,
    /// Study directory (`arms/<name>/{sft,eval}`, study.json, study.md, study.png). Arms whose
    /// checkpoint or evaluation exists are not redone.
    #[arg(long)]
    pub out: PathBuf,
    /// Only rewrite the report from what `--out` holds (no training, no evaluation).
    #[arg(long)]
    pub report_only: bool,
    /// With `--report-only`: time the latency table now (on an otherwise idle machine; a full
    /// run times it after its last arm).
    #[arg(long, requires = "report_only")]
    pub bench: bool,
    /// List every command the study would still run, with a rough wall time; run nothing.
    #[arg(long, conflicts_with = "report_only")]
    pub dry_run: bool,
    /// Take the results of arms this study's report (`study.json`, e.g. the committed
    /// `docs/figures/study_metaworld.json`) holds, so only the others run here. Arms are taken only
    /// when data, world model, recipe, tasks, episodes and sim seed agree and the arm is
    /// specified identically; the rest run as usual.
    #[arg(long = "import", value_name = "REPORT", conflicts_with = "dry_run")]
    pub import: Option<PathBuf>,
    /// Timed queries per K of the latency table.
    #[arg(long, default_value_t = 20)]
    pub bench_iters: usize,
}

pub fn run(a: StudyArgs) -> anyhow::Result<()> {
    if a.dry_run {
        print!("{}", pearl_train::study::dry_run(&a.config, &a.out)?);
        return Ok(());
    }
    if let Some(report) = &a.import {
        let study = pearl_train::study::StudyConfig::load(&a.config)?;
        let done = pearl_train::study::import::import(&a.out, &study, report)?;
        eprintln!(
            "imported {} arm(s) from {}: {}",
            done.arms.len(),
            report.display(),
            done.arms.join(", ")
        );
        for (name, why) in &done.skipped {
            eprintln!("  not imported: {name} ({why})");
        }
    }
    let outputs = if a.report_only {
        let study = pearl_train::study::StudyConfig::load(&a.config)?;
        pearl_train::study::write_report(&a.out, &study, a.bench.then_some(a.bench_iters))?
    } else {
        let exe = std::env::current_exe()?;
        pearl_train::study::run(&exe, &a.config, &a.out, a.bench_iters)?
    };
    print!("{}", outputs.report.markdown());
    eprintln!(
        "study: {}\ntable: {}\nplot: {}",
        outputs.json.display(),
        outputs.markdown.display(),
        outputs.plot.display()
    );
    Ok(())
}
