//! `cargo run -p pearl-train --example plot_run -- <run_dir>`: plot `<run_dir>/metrics.jsonl`.

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .ok_or_else(|| anyhow::anyhow!("usage: plot_run <run_dir>"))?;
    for p in pearl_train::plot::plot_run(std::path::Path::new(&dir))? {
        println!("{}", p.display());
    }
    Ok(())
}
