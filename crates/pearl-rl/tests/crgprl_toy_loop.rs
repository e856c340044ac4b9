//! The CRG-PRL pieces wired end to end on a toy policy whose mean is a free parameter and whose
//! reward prefers edits near a target: same-state branching, group advantages, PPO ratio and
//! clipped loss, KL / edit guardrails. The loop must move the mean toward the target, and the
//! whole objective's gradient must match finite differences.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, SGD};
use pearl_nn::gradcheck::check_var;
use pearl_nn::rng::Rng;
use pearl_rl::objective::n_z_of;
use pearl_rl::{
    branch_actions, branch_latents, edit_penalty, group_advantages, kl_guardrail, log_ratio,
    ppo_clip_loss, total_loss, RlConfig,
};

/// Reward of each branch: `-mean((z' - target)^2)` of its post-edit latent.
fn rewards(z: &Tensor, target: &Tensor, m: usize) -> anyhow::Result<Vec<f32>> {
    let t = pearl_rl::repeat_branches(target, m)?;
    Ok((z - t)?
        .sqr()?
        .flatten_from(1)?
        .mean(1)?
        .neg()?
        .to_vec1::<f32>()?)
}

#[test]
fn toy_loop_moves_the_mean_toward_higher_reward() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let cfg = RlConfig {
        lambda_kl: 0.0,
        lambda_edit: 0.0,
        ..RlConfig::paper()
    };
    let (b, d, m) = (2, 4, cfg.m);
    let mut rng = Rng::new(3);
    let z_base = rng.randn((b, 8, d), DType::F32, &dev)?;
    let w_k = 0.169;
    // The best edit puts z' on target: a* = (target - z) / w.
    let target = (&z_base + rng.randn((b, 8, d), DType::F32, &dev)?)?;
    let a_star = ((&target - &z_base)? / w_k)?;
    let mu = Var::from_tensor(&Tensor::zeros((b, 8, d), DType::F32, &dev)?)?;
    let dist = |mu: &Var| -> anyhow::Result<f32> {
        Ok((mu.as_tensor() - &a_star)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()?)
    };
    let d0 = dist(&mu)?;
    let sigma = 0.5;
    let mut opt = SGD::new(vec![mu.clone()], 0.5)?;
    for _ in 0..60 {
        let mu_old = mu.as_tensor().detach();
        let (a, _) = branch_actions(&mu_old, sigma, m, &mut rng)?;
        let z = branch_latents(&z_base, &a, w_k)?;
        let adv = group_advantages(&rewards(&z, &target, m)?, m, cfg.eps_adv, cfg.min_group_std)?;
        let (adv_t, mask) = adv.to_tensors(&dev)?;
        let lr = log_ratio(&a, mu.as_tensor(), &mu_old, sigma)?;
        let (loss, _clip) = ppo_clip_loss(&lr, &adv_t, &mask, cfg.eps_clip)?;
        opt.backward_step(&loss)?;
    }
    let d1 = dist(&mu)?;
    eprintln!("mean squared distance to the best edit: {d0:.3} -> {d1:.3}");
    assert!(d1 < 0.5 * d0, "{d0} -> {d1}");
    Ok(())
}

#[test]
fn full_objective_gradient_matches_finite_differences() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let cfg = RlConfig::paper();
    let (b, d, m) = (2, 3, 4);
    let mut rng = Rng::new(8);
    let mu_sft = rng.randn((b, 8, d), DType::F64, &dev)?;
    let mu = Var::from_tensor(&(&mu_sft + (rng.randn((b, 8, d), DType::F64, &dev)? * 0.05)?)?)?;
    let mu_old = (mu.as_tensor() + (rng.randn((b, 8, d), DType::F64, &dev)? * 0.02)?)?;
    let sigma = 0.3;
    let (a, _) = branch_actions(&mu_old, sigma, m, &mut rng)?;
    let adv = Tensor::from_vec(
        rng.normal_vec(b * m)
            .into_iter()
            .map(f64::from)
            .collect::<Vec<_>>(),
        b * m,
        &dev,
    )?;
    let mask = Tensor::ones(b * m, DType::F64, &dev)?;
    let n_z = n_z_of(&mu_sft)?;
    let loss = || -> candle_core::Result<Tensor> {
        let f = || -> anyhow::Result<Tensor> {
            let lr = log_ratio(&a, mu.as_tensor(), &mu_old, sigma)?;
            let (crg, _) = ppo_clip_loss(&lr, &adv, &mask, cfg.eps_clip)?;
            let mus = [mu.as_tensor().clone()];
            let sft = [mu_sft.clone()];
            let kl = kl_guardrail(&mus, &sft, &[sigma], n_z)?;
            let ed = edit_penalty(&mus, &sft, &[0.169], &[0.05], n_z)?;
            // Stands in for the action MSE through the frozen head.
            let bc = (mu.as_tensor().sqr()?.mean_all()? * 0.5)?;
            total_loss(&crg, &kl, &ed, &bc, &cfg)
        };
        f().map_err(|e| candle_core::Error::Msg(e.to_string()))
    };
    let c = check_var("mu", &mu, 8, 1e-6, &loss)?;
    assert!(c.max_rel_err < 1e-5, "{c:?}");
    Ok(())
}
