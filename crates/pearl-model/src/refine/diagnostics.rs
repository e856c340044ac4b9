//! Is the refinement loop using the world model? Per-round magnitudes of the world query and
//! of the write-back, and the plan sensitivity of the imagined future.
//!
//! - `beta_k` and `plan_to_anchor_k = ||beta_k P_plan(z_k)|| / ||q_anchor||` (Sec. 3.2, Eq. (2)):
//!   how far the plan moves the world query away from the anchor.
//! - `writeback_rms_k = RMS(w_k delta_k)` (Sec. 3.3, Eq. (5)): how much each round edits the plan.
//! - plan sensitivity: the change of the imagined future `o = WM(q; eps_o)` when the plan term of
//!   the query comes from another sample (anchor kept), divided by the change when the anchor
//!   (the observation's part) comes from another sample (plan kept). Zero means the world model
//!   ignores the plan; the rollout template eps_o is the same in all three calls.
//! - edit spread: how much of the rounds' total edit `z_K - z_0` (Eq. (5) summed over k) changes
//!   when only the rollout template changes. The world model's rollout is stochastic (its DDIM
//!   start noise), so the part of the edit that follows the template is noise the action head
//!   sees in training; the rest is a function of the observation and the plan. And how much of
//!   the edit changes when the FutureEncoder reads zeros instead: whether RefineNet reads the
//!   future at all.

use candle_core::{DType, Result, Tensor};
use pearl_world_model::{LatentWorldModel, RolloutNoise};

use super::rollout::{RefineTrace, RefinementLoop};

/// Per-round magnitudes of one forward (batch means).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoundMagnitudes {
    pub beta: Vec<f64>,
    pub plan_to_anchor: Vec<f64>,
    pub writeback_rms: Vec<f64>,
}

fn row_norms(x: &Tensor) -> Result<Tensor> {
    x.to_dtype(DType::F32)?
        .flatten_from(1)?
        .sqr()?
        .sum(1)?
        .sqrt()
}

fn scalar(x: &Tensor) -> Result<f64> {
    x.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// Magnitudes of every round of `trace` (no gradient).
pub fn round_magnitudes(lp: &RefinementLoop, trace: &RefineTrace) -> Result<RoundMagnitudes> {
    let beta: Vec<f64> = lp.composer.beta().to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let anchor = row_norms(&trace.q_anchor.detach())?;
    let mut m = RoundMagnitudes::default();
    for r in &trace.rounds {
        m.beta.push(beta.get(r.k).copied().unwrap_or(f64::NAN));
        let plan = row_norms(&(r.q.detach() - trace.q_anchor.detach())?)?;
        m.plan_to_anchor
            .push(scalar(&(plan / (anchor.clone() + 1e-12)?)?.mean_all()?)?);
        let d = r.delta.detach().to_dtype(DType::F32)?;
        m.writeback_rms
            .push(lp.schedule.write_back(r.k) * scalar(&d.sqr()?.mean_all()?)?.sqrt());
    }
    Ok(m)
}

/// Plan sensitivity of round `k`'s world query (see the module docs).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlanSensitivity {
    /// RMS change of the imagined latent when the plan comes from another sample.
    pub plan_swap_rms: f64,
    /// RMS change when the anchor comes from another sample.
    pub anchor_swap_rms: f64,
    /// `plan_swap_rms / anchor_swap_rms`.
    pub ratio: f64,
}

/// `z_vis` (B, 4, D) and plans `z` (B, 8, D) of B >= 2 samples; `perm[i]` is the donor of row
/// i (`perm[i] != i`). Evaluates `WM(q_anchor_i + beta_k P_plan(z_i))` against the same query
/// with the donor's plan, and with the donor's anchor.
pub fn plan_sensitivity(
    lp: &RefinementLoop,
    wm: &dyn LatentWorldModel,
    z_vis: &Tensor,
    z: &Tensor,
    k: usize,
    perm: &[u32],
    noise: &RolloutNoise,
) -> Result<PlanSensitivity> {
    let b = z.dim(0)?;
    if b < 2 || perm.len() != b || perm.iter().enumerate().any(|(i, &j)| i == j as usize) {
        candle_core::bail!(
            "plan sensitivity needs B >= 2 rows and a donor permutation without fixed points"
        );
    }
    let idx = Tensor::new(perm, z.device())?;
    let anchor = lp.composer.anchor(z_vis, false)?;
    let anchor_d = anchor.index_select(&idx, 0)?;
    let z_d = z.contiguous()?.index_select(&idx, 0)?;
    let o = |a: &Tensor, p: &Tensor| -> Result<Tensor> {
        let q = lp.composer.query(a, p, k, false)?;
        wm.imagine(&q, noise, false)?.to_dtype(DType::F32)
    };
    let base = o(&anchor, z)?;
    let rms = |x: Tensor| -> Result<f64> { Ok(scalar(&(x - &base)?.sqr()?.mean_all()?)?.sqrt()) };
    let plan_swap_rms = rms(o(&anchor, &z_d)?)?;
    let anchor_swap_rms = rms(o(&anchor_d, z)?)?;
    Ok(PlanSensitivity {
        plan_swap_rms,
        anchor_swap_rms,
        ratio: plan_swap_rms / anchor_swap_rms.max(1e-12),
    })
}

/// The rounds' edit of the plan under two rollout templates (see the module docs).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EditSpread {
    /// RMS of `z_K - z_0` with the first template.
    pub edit_rms: f64,
    /// RMS of `z_K(template a) - z_K(template b)`, both from the same `z_0`.
    pub template_rms: f64,
    /// `template_rms / (sqrt(2) edit_rms)`: for an edit `d + n` whose noise part `n` is drawn
    /// independently per template, `RMS(n) / RMS(d + n)`: 0 when the edit does not depend on
    /// the template, ~1 when it is all template noise (0 when there is no edit).
    pub noise_ratio: f64,
    /// Where a template change dies out, round 0 (same query in both): RMS change of the
    /// imagined latent `o_0`, and of the FutureEncoder's summary tokens `s_0`, with their RMS
    /// (0 without rounds).
    pub future_template_rms: f64,
    pub summary_template_rms: f64,
    pub summary_rms: f64,
    /// RMS of `z_K - z_K(zero future)`: the part of the edit that reads the future at all (the
    /// same refinement, template a, with the FutureEncoder given zeros, as
    /// `FutureControl::Zeros`), and its share of `edit_rms`.
    pub zero_future_rms: f64,
    pub future_share: f64,
}

/// [`EditSpread`] of two refinements `a`, `b` of the same `z_0` with different templates, and
/// `blind`, refinement `a` with a zero future.
pub fn edit_spread(
    z_0: &Tensor,
    a: &RefineTrace,
    b: &RefineTrace,
    blind: &RefineTrace,
) -> Result<EditSpread> {
    let rms = |x: Tensor| -> Result<f64> {
        Ok(scalar(&x.to_dtype(DType::F32)?.sqr()?.mean_all()?)?.sqrt())
    };
    let edit_rms = rms((&a.z_final - z_0)?.detach())?;
    let template_rms = rms((&a.z_final - &b.z_final)?.detach())?;
    let zero_future_rms = rms((&a.z_final - &blind.z_final)?.detach())?;
    let share = |x: f64| if edit_rms > 0.0 { x / edit_rms } else { 0.0 };
    let noise_ratio = share(template_rms) / std::f64::consts::SQRT_2;
    let future_share = share(zero_future_rms);
    let (mut future_template_rms, mut summary_template_rms, mut summary_rms) = (0.0, 0.0, 0.0);
    if let (Some(ra), Some(rb)) = (a.rounds.first(), b.rounds.first()) {
        future_template_rms = rms((&ra.o - &rb.o)?.detach())?;
        summary_template_rms = rms((&ra.s.tokens - &rb.s.tokens)?.detach())?;
        summary_rms = rms(ra.s.tokens.detach())?;
    }
    Ok(EditSpread {
        edit_rms,
        template_rms,
        noise_ratio,
        future_template_rms,
        summary_template_rms,
        summary_rms,
        zero_future_rms,
        future_share,
    })
}

/// A donor permutation for `b` rows without fixed points: row i takes row (i + 1) mod b.
pub fn cyclic_donors(b: usize) -> Vec<u32> {
    (0..b).map(|i| ((i + 1) % b) as u32).collect()
}
