//! `pearl probe`: what a trained policy reads, measured open loop on a dataset's own frames.
//!
//! Closed-loop success says *that* a policy fails, not *why*. This probe feeds the policy the
//! recorded observations of every episode at a few points (the first frame, the middle one)
//! and compares its action chunks with the demonstrations':
//!
//! * `spread_ratio`: across the episodes of one task, the spread (std) of the policy's
//!   chunk-mean action over the expert's. At the first frame the proprio is the same in every
//!   episode of a Meta-World task, so the expert's spread comes from the scene alone (goal,
//!   object placement): a policy with ratio ~0 acts the same whatever it sees.
//! * `image_swap`: the change of the policy's chunk when its images are replaced by another
//!   episode's at the same point (proprio and prompt kept), over the change between those two
//!   episodes' expert chunks. ~1: the policy responds to the scene as the expert does; ~0: the
//!   images do not reach the action.
//! * `history_swap`: the same with the proprio history swapped and the images kept.
//! * `corr`: Pearson correlation of the policy's and the expert's chunk means over episodes
//!   (mean over the action dimensions that vary), and `mae` their mean absolute difference.
//! * `plan_image_swap` / `plan_history_swap` (and `vis_...` for the visual tokens): where the
//!   action loses what the images carry. The RMS change of the backbone's meta-query outputs,
//!   the plan tokens `z~_0` and the visual tokens `z_vis` (Sec. 3.2), under the same swaps,
//!   over their RMS: if the images move the plan tokens but not the action, the action head
//!   drops them; if they do not move the tokens, the backbone does.
//!
//! Everything is in the dataset's action units; "chunk mean" averages the first
//! `min(H, frames left)` actions.

use std::collections::BTreeMap;

use anyhow::Context;
use candle_core::Tensor;
use pearl_data::{LeRobotDataset as Dataset, SampleSpec};
use pearl_rl::mdp::rms;
use pearl_runtime::Policy;
use pearl_serve::{ImageU8, PolicyInput};
use serde::Serialize;

/// Where in an episode the probe looks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ProbePoint {
    /// Frame 0: the proprio carries nothing episode-specific.
    Start,
    /// Frame `length / 2`.
    Middle,
}

impl ProbePoint {
    fn frame(self, length: usize) -> usize {
        match self {
            Self::Start => 0,
            Self::Middle => length / 2,
        }
    }
}

/// The probe of one task at one point.
#[derive(Clone, Debug, Serialize)]
pub struct TaskProbe {
    pub task: String,
    pub point: ProbePoint,
    pub episodes: usize,
    /// Per action dimension, std over episodes of the expert's chunk mean.
    pub expert_std: Vec<f64>,
    /// The same for the policy.
    pub policy_std: Vec<f64>,
    /// `sum(policy_std) / sum(expert_std)`.
    pub spread_ratio: f64,
    pub corr: Option<f64>,
    pub mae: f64,
    pub image_swap: f64,
    pub history_swap: f64,
    pub plan_image_swap: f64,
    pub plan_history_swap: f64,
    pub vis_image_swap: f64,
    pub vis_history_swap: f64,
    /// Scales of the LLM's input tokens on these frames.
    pub input_tokens: InputTokenScales,
}

/// The backbone's meta-query outputs `(z_vis, z~_0)` of a batch, evaluation mode.
fn tokens(policy: &Policy, batch: &[PolicyInput]) -> anyhow::Result<(Tensor, Tensor)> {
    let input = policy.preprocessor().process(batch)?;
    Ok(policy.model().encode(&input, false)?)
}

/// RMS of the tokens the backbone's LLM reads, before its first layer, by kind. The vision
/// tokens also split into the part that varies over the batch (`v - mean_b v`: what tells one
/// observation from another) and their mean over batch and patches (a direction every vision
/// token shares): a kind, or a part, much smaller than the others weighs little once the
/// LLM's RMSNorm has scaled each token.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct InputTokenScales {
    pub vision: f64,
    pub vision_varying: f64,
    pub vision_shared: f64,
    pub proprio: f64,
    pub meta_query: f64,
}

fn input_token_scales(policy: &Policy, batch: &[PolicyInput]) -> anyhow::Result<InputTokenScales> {
    let input = policy.preprocessor().process(batch)?;
    let m = policy.model();
    let v = m.backbone().vision_tokens(&input.images, false)?;
    Ok(InputTokenScales {
        vision: rms(&v)?,
        vision_varying: rms(&v.broadcast_sub(&v.mean_keepdim(0)?)?)?,
        vision_shared: rms(&v.mean_keepdim(0)?.mean_keepdim(1)?)?,
        proprio: rms(&m.proprio_encoder().forward_t(&input.proprio, false)?)?,
        meta_query: rms(&m.meta_queries().expand(batch.len())?)?,
    })
}

/// `RMS(b - a) / RMS(a)`.
fn relative_change(a: &Tensor, b: &Tensor) -> anyhow::Result<f64> {
    let base = rms(a)?;
    Ok(if base > 1e-12 {
        rms(&(b - a)?)? / base
    } else {
        f64::NAN
    })
}

/// One probed frame: the policy's input and the expert's chunk mean there.
struct Probed {
    input: PolicyInput,
    expert: Vec<f64>,
}

fn chunk_mean(rows: &[Vec<f32>]) -> Vec<f64> {
    let d = rows.first().map_or(0, |r| r.len());
    let mut m = vec![0.0; d];
    for r in rows {
        for (a, &x) in m.iter_mut().zip(r) {
            *a += x as f64 / rows.len() as f64;
        }
    }
    m
}

fn std(xs: &[Vec<f64>], k: usize) -> f64 {
    let n = xs.len() as f64;
    let mean = xs.iter().map(|x| x[k]).sum::<f64>() / n;
    (xs.iter().map(|x| (x[k] - mean).powi(2)).sum::<f64>() / n).sqrt()
}

fn pearson(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    (va > 1e-12 && vb > 1e-12).then(|| cov / (va * vb).sqrt())
}

fn l1(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len().max(1) as f64
}

fn image_u8(ds: &Dataset, key: &str, row: usize) -> anyhow::Result<ImageU8> {
    let img = ds.image(key, row)?;
    ImageU8::new(img.height() as usize, img.width() as usize, img.into_raw())
}

/// The policy's input at global row `row` of an episode starting at `from`: the dataset's
/// images, the last `history` states (the first repeated before the episode has that many,
/// as training pads), the frame's task string.
fn input_at(policy: &Policy, ds: &Dataset, from: usize, row: usize) -> anyhow::Result<PolicyInput> {
    let cfg = policy.config();
    let state_key = SampleSpec::default().state_key;
    let images = cfg
        .cameras
        .iter()
        .map(|k| image_u8(ds, k, row))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let history = (0..cfg.proprio.history)
        .rev()
        .map(|back| {
            Ok(ds
                .row(&state_key, row.saturating_sub(back).max(from))?
                .to_vec())
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let state = history.last().cloned().context("empty proprio history")?;
    Ok(PolicyInput {
        images,
        state,
        history,
        prompt: ds.task(row).to_string(),
    })
}

/// Probe `policy` on every episode of `ds` at `points` (at most `max_episodes` per task).
pub fn probe(
    policy: &Policy,
    ds: &Dataset,
    points: &[ProbePoint],
    max_episodes: usize,
) -> anyhow::Result<Vec<TaskProbe>> {
    let h = policy.config().action_head.horizon;
    let action_key = SampleSpec::default().action_key;
    let mut by_task: BTreeMap<String, Vec<(usize, usize)>> = BTreeMap::new();
    for e in ds.episodes() {
        if e.length == 0 {
            continue;
        }
        let list = by_task.entry(ds.task(e.from).to_string()).or_default();
        if list.len() < max_episodes {
            list.push((e.from, e.length));
        }
    }
    let mut out = Vec::new();
    for (task, eps) in &by_task {
        if eps.len() < 2 {
            continue; // a spread needs two episodes
        }
        for &point in points {
            let probed = eps
                .iter()
                .map(|&(from, len)| {
                    let t = point.frame(len);
                    let expert: Vec<Vec<f32>> = (from + t..from + (t + h).min(len))
                        .map(|r| Ok(ds.row(&action_key, r)?.to_vec()))
                        .collect::<anyhow::Result<_>>()?;
                    Ok(Probed {
                        input: input_at(policy, ds, from, from + t)?,
                        expert: chunk_mean(&expert),
                    })
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let inputs: Vec<PolicyInput> = probed.iter().map(|p| p.input.clone()).collect();
            let pol: Vec<Vec<f64>> = policy
                .act_batch(&inputs)?
                .iter()
                .map(|c| chunk_mean(c))
                .collect();
            // Episode i with episode (i + 1)'s images / history.
            let n = probed.len();
            let swapped = |images: bool| -> Vec<PolicyInput> {
                (0..n)
                    .map(|i| {
                        let (mine, other) = (&probed[i].input, &probed[(i + 1) % n].input);
                        let mut x = mine.clone();
                        if images {
                            x.images = other.images.clone();
                        } else {
                            x.history = other.history.clone();
                            x.state = other.state.clone();
                        }
                        x
                    })
                    .collect()
            };
            let expert_change: f64 = (0..n)
                .map(|i| l1(&probed[i].expert, &probed[(i + 1) % n].expert))
                .sum();
            let swap_effect = |images: bool| -> anyhow::Result<f64> {
                let acted = policy.act_batch(&swapped(images))?;
                let change: f64 = acted
                    .iter()
                    .zip(&pol)
                    .map(|(c, p)| l1(&chunk_mean(c), p))
                    .sum();
                Ok(if expert_change > 1e-12 {
                    change / expert_change
                } else {
                    f64::NAN
                })
            };
            let (vis, plan) = tokens(policy, &inputs)?;
            let scales = input_token_scales(policy, &inputs)?;
            let (vis_i, plan_i) = tokens(policy, &swapped(true))?;
            let (vis_h, plan_h) = tokens(policy, &swapped(false))?;
            let expert: Vec<Vec<f64>> = probed.iter().map(|p| p.expert.clone()).collect();
            let d = expert[0].len();
            let expert_std: Vec<f64> = (0..d).map(|k| std(&expert, k)).collect();
            let policy_std: Vec<f64> = (0..d).map(|k| std(&pol, k)).collect();
            let corrs: Vec<f64> = (0..d)
                .filter_map(|k| {
                    let a: Vec<f64> = expert.iter().map(|x| x[k]).collect();
                    let b: Vec<f64> = pol.iter().map(|x| x[k]).collect();
                    pearson(&a, &b)
                })
                .collect();
            let es: f64 = expert_std.iter().sum();
            out.push(TaskProbe {
                task: task.clone(),
                point,
                episodes: n,
                spread_ratio: if es > 1e-12 {
                    policy_std.iter().sum::<f64>() / es
                } else {
                    f64::NAN
                },
                expert_std,
                policy_std,
                corr: (!corrs.is_empty()).then(|| corrs.iter().sum::<f64>() / corrs.len() as f64),
                mae: expert.iter().zip(&pol).map(|(e, p)| l1(e, p)).sum::<f64>() / n as f64,
                image_swap: swap_effect(true)?,
                history_swap: swap_effect(false)?,
                plan_image_swap: relative_change(&plan, &plan_i)?,
                plan_history_swap: relative_change(&plan, &plan_h)?,
                vis_image_swap: relative_change(&vis, &vis_i)?,
                vis_history_swap: relative_change(&vis, &vis_h)?,
                input_tokens: scales,
            });
        }
    }
    anyhow::ensure!(
        !out.is_empty(),
        "no task of {} has two episodes to compare",
        ds.root().display()
    );
    Ok(out)
}

/// The report as a Markdown table.
pub fn markdown(rows: &[TaskProbe]) -> String {
    let mut s = String::from(
        "| task | point | episodes | spread ratio | image swap | history swap | corr | MAE | plan tokens: image / history swap | visual tokens: image / history swap | input RMS: vision (varying / shared) / proprio / meta-query |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {:?} | {} | {:.3} | {:.3} | {:.3} | {} | {:.3} | {:.4} / {:.4} | {:.4} / {:.4} | {:.2} ({:.3} / {:.2}) / {:.2} / {:.3} |\n",
            r.task,
            r.point,
            r.episodes,
            r.spread_ratio,
            r.image_swap,
            r.history_swap,
            r.corr.map_or("-".into(), |c| format!("{c:.2}")),
            r.mae,
            r.plan_image_swap,
            r.plan_history_swap,
            r.vis_image_swap,
            r.vis_history_swap,
            r.input_tokens.vision,
            r.input_tokens.vision_varying,
            r.input_tokens.vision_shared,
            r.input_tokens.proprio,
            r.input_tokens.meta_query
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_of_known_values() {
        assert_eq!(
            chunk_mean(&[vec![1.0, 2.0], vec![3.0, 4.0]]),
            vec![2.0, 3.0]
        );
        let xs = vec![vec![0.0], vec![2.0]];
        assert!((std(&xs, 0) - 1.0).abs() < 1e-12);
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert!(pearson(&[1.0, 1.0], &[0.0, 1.0]).is_none());
        assert!((l1(&[0.0, 1.0], &[1.0, 3.0]) - 1.5).abs() < 1e-12);
    }
}
