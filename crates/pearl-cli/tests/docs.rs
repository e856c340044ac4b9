//! The text the repository shows a newcomer, checked against the code: every `pearl ...`
//! command in README's code blocks (and inline ones with flags) and in the scripts parses
//! against the CLI, README's step-by-step list runs the commands `scripts/quickstart.sh` runs,
//! and the crate dependency graphs written in `docs/architecture.md` and `docs/conventions.md`
//! are `cargo metadata`'s.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use clap::Parser;
use pearl_cli::Cli;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn read(rel: &str) -> String {
    let p = root().join(rel);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
}

/// The fenced blocks of a Markdown text: `(info string, body)`.
fn fenced_blocks(md: &str) -> Vec<(String, String)> {
    let mut out = vec![];
    let mut cur: Option<(String, String)> = None;
    for line in md.lines() {
        let t = line.trim_start();
        match (&mut cur, t.strip_prefix("```")) {
            (None, Some(info)) => cur = Some((info.trim().to_string(), String::new())),
            (Some(_), Some(_)) => out.push(cur.take().unwrap()),
            (Some((_, body)), None) => {
                body.push_str(line);
                body.push('\n');
            }
            (None, None) => {}
        }
    }
    out
}

/// Shell lines with `\` continuations joined, comments and output redirections dropped.
fn shell_commands(text: &str) -> Vec<String> {
    let mut out = vec![];
    let mut acc = String::new();
    for line in text.lines() {
        let line = line.trim_end();
        if let Some(head) = line.strip_suffix('\\') {
            acc.push_str(head);
            acc.push(' ');
            continue;
        }
        acc.push_str(line);
        let mut cmd = std::mem::take(&mut acc);
        if let Some(i) = cmd.find(" #") {
            cmd.truncate(i);
        }
        if let Some(i) = cmd.find(" > ") {
            cmd.truncate(i);
        }
        let cmd = cmd.split_whitespace().collect::<Vec<_>>().join(" ");
        if !cmd.is_empty() {
            out.push(cmd);
        }
    }
    out
}

/// Shell variables replaced by placeholders: `$((..))` by `1`, `${X:-d}` by `d`, `$X` by `X`.
fn substitute_vars(cmd: &str) -> String {
    let mut s = cmd.replace('"', "");
    while let Some(i) = s.find("$((") {
        let j = s[i..].find("))").map(|j| i + j + 2).unwrap_or(s.len());
        s.replace_range(i..j, "1");
    }
    while let Some(i) = s.find("${") {
        let j = s[i..].find('}').map(|j| i + j + 1).unwrap_or(s.len());
        let inner = &s[i + 2..j - 1];
        let v = match inner.split_once(":-") {
            Some((_, d)) => d.to_string(),
            None => inner.to_string(),
        };
        s.replace_range(i..j, &v);
    }
    s.replace('$', "")
}

fn assert_parses(cmd: &str, source: &str) {
    let args: Vec<&str> = cmd.split_whitespace().collect();
    assert_eq!(args.first(), Some(&"pearl"), "{source}: `{cmd}`");
    if let Err(e) = Cli::try_parse_from(&args) {
        panic!("{source}: `{cmd}` does not parse:\n{e}");
    }
}

/// `pearl ...` lines of README's bash blocks.
fn readme_block_commands() -> Vec<String> {
    fenced_blocks(&read("README.md"))
        .into_iter()
        .filter(|(info, _)| info == "bash")
        .flat_map(|(_, body)| shell_commands(&body))
        .filter(|c| c.starts_with("pearl "))
        .collect()
}

/// `"$PEARL" ...` lines of a script, with its variables replaced by placeholders.
fn script_commands(rel: &str) -> Vec<String> {
    shell_commands(&read(rel))
        .into_iter()
        .filter_map(|c| {
            // `"$PEARL" ...`, or scripts/stage.sh's `train_stage DIR STEPS "$PEARL" ...`.
            let c = match c.strip_prefix("train_stage ") {
                Some(rest) => rest.splitn(3, ' ').nth(2)?,
                None => c.as_str(),
            };
            c.strip_prefix("\"$PEARL\" ")
                .map(|r| format!("pearl {}", substitute_vars(r)))
        })
        .collect()
}

/// The subcommand path of a command line (`data stats`, `train`, ...).
fn subcommand(cmd: &str) -> String {
    let mut it = cmd.split_whitespace().skip(1);
    let first = it.next().unwrap_or_default().to_string();
    if first == "data" {
        format!("data {}", it.next().unwrap_or_default())
    } else {
        first
    }
}

#[test]
fn readme_commands_parse() {
    let blocks = readme_block_commands();
    assert!(blocks.len() >= 8, "README's code blocks: {blocks:?}");
    for c in &blocks {
        assert_parses(c, "README.md code block");
    }
    // Inline `pearl ...` spans with flags (a bare `pearl eval` names a command, it is not a
    // command line; spans with `[..]` show optional arguments).
    let md = read("README.md");
    let mut prose = String::new();
    let mut in_block = false;
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            in_block = !in_block;
        } else if !in_block {
            prose.push_str(line);
            prose.push('\n');
        }
    }
    let spans: Vec<String> = prose
        .split('`')
        .skip(1)
        .step_by(2)
        .map(|s| s.split_whitespace().collect::<Vec<_>>().join(" "))
        .filter(|s| s.starts_with("pearl ") && s.contains(" --") && !s.contains('['))
        .collect();
    assert!(spans.len() >= 5, "README's inline commands: {spans:?}");
    for s in &spans {
        assert_parses(s, "README.md inline");
    }
}

#[test]
fn script_commands_parse() {
    for script in [
        "scripts/quickstart.sh",
        "scripts/train_world_model.sh",
        "scripts/libero.sh",
    ] {
        let cmds = script_commands(script);
        assert!(!cmds.is_empty(), "{script} runs no `\"$PEARL\"` command");
        for c in &cmds {
            assert_parses(c, script);
        }
    }
}

/// README's step-by-step list is the sequence of `pearl` commands `scripts/quickstart.sh`
/// runs (with `TRAIN_WM` unset), in order.
#[test]
fn readme_steps_follow_the_quickstart_script() {
    let md = read("README.md");
    let steps = fenced_blocks(&md)
        .into_iter()
        .filter(|(info, _)| info == "bash")
        .map(|(_, body)| shell_commands(&body))
        .find(|cmds| {
            cmds.iter()
                .any(|c| c.contains("pearl-sim record-metaworld"))
        })
        .expect("README has no step-by-step block (the one that records the demonstrations)");
    let readme: Vec<String> = steps
        .iter()
        .filter(|c| c.starts_with("pearl "))
        .map(|c| subcommand(c))
        .collect();
    let script: Vec<String> = script_commands("scripts/quickstart.sh")
        .iter()
        .map(|c| subcommand(c))
        .collect();
    assert_eq!(readme, script, "README's steps vs scripts/quickstart.sh");
    // The flags too: each README step passes the flags the script passes.
    let flags = |c: &str| -> BTreeSet<String> {
        c.split_whitespace()
            .filter(|t| t.starts_with("--"))
            .map(String::from)
            .collect()
    };
    let readme_cmds: Vec<&String> = steps.iter().filter(|c| c.starts_with("pearl ")).collect();
    for (r, s) in readme_cmds
        .iter()
        .zip(script_commands("scripts/quickstart.sh"))
    {
        assert_eq!(flags(r), flags(&s), "README `{r}` vs script `{s}`");
    }
}

/// `crate: dep, dep` lines of the fenced block after each `<!-- crate-graph` marker.
fn documented_graphs(md: &str) -> Vec<BTreeMap<String, BTreeSet<String>>> {
    let mut out = vec![];
    for (i, _) in md.match_indices("<!-- crate-graph") {
        let rest = &md[i..];
        let (_, body) = fenced_blocks(rest)
            .into_iter()
            .next()
            .expect("a crate-graph marker without a block");
        let mut g = BTreeMap::new();
        for line in body.lines().filter(|l| !l.trim().is_empty()) {
            let (name, deps) = line
                .split_once(':')
                .unwrap_or_else(|| panic!("crate-graph line without `:`: {line}"));
            let deps: BTreeSet<String> = deps
                .split(',')
                .map(|d| d.trim().to_string())
                .filter(|d| !d.is_empty())
                .collect();
            assert!(
                g.insert(name.trim().to_string(), deps).is_none(),
                "{name} listed twice"
            );
        }
        out.push(g);
    }
    out
}

/// Each workspace crate and its normal (not dev or build) dependencies on workspace crates.
fn metadata_graph() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root())
        .output()
        .expect("cannot run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata JSON");
    let packages = m["packages"].as_array().expect("packages");
    let members: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|n| members.contains(n))
                .collect();
            (p["name"].as_str().unwrap().to_string(), deps)
        })
        .collect()
}

#[test]
fn documented_crate_graphs_match_cargo_metadata() {
    let actual = metadata_graph();
    assert!(actual.contains_key("pearl-cli"), "{actual:?}");
    for doc in ["docs/architecture.md", "docs/conventions.md"] {
        let graphs = documented_graphs(&read(doc));
        assert_eq!(graphs.len(), 1, "{doc}: one crate-graph block expected");
        assert_eq!(
            graphs[0], actual,
            "{doc}'s crate graph differs from `cargo metadata` (left: the doc)"
        );
    }
}
