//! CUDA against the CPU, built only with `--features cuda` (`scripts/setup_cuda.sh`, then
//! `source scripts/cuda_env.sh && cargo test --features cuda -p pearl-cli --test cuda`):
//! the small preset's forward from the same seed and weights gives the CPU's actions in f32,
//! one SFT step gives the CPU's loss and gradients, checkpoints written from CUDA weights load
//! on the CPU and the reverse, and a bf16 forward on CUDA agrees with bf16 on the CPU to the
//! tolerance of `pearl-model`'s bf16 test. Every parameter and every random draw is made on the
//! host from a seed (`pearl_nn::rng`), so both devices start from identical numbers.
//!
//! Without a CUDA device each test prints why and passes: these checks are for a GPU machine.
#![cfg(feature = "cuda")]

use candle_core::{DType, Device, Tensor};
use pearl_model::checkpoint::{self, FrozenSources, Manifest, WEIGHTS_FILE};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput, PolicyOutput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_train::losses::action_mse;

/// f32 agreement asked of CUDA: the largest difference over the largest CPU magnitude.
const F32_REL: f32 = 1e-4;
/// Gradients pass through the whole network backwards: a little more slack.
const GRAD_REL: f32 = 1e-3;
/// `crates/pearl-model/tests/bf16.rs`'s bound on bf16 z_K (relative to its scale).
const BF16_REL: f32 = 0.1;
const SEED: u64 = 7;

/// CUDA device 0 with exact f32 GEMMs (no TF32), or `None` (and why) when there is none.
fn cuda() -> Option<Device> {
    match Device::new_cuda(0) {
        Ok(dev) => {
            candle_core::cuda::set_gemm_reduced_precision_f32(false);
            Some(dev)
        }
        Err(e) => {
            // The first line only: candle appends a backtrace when RUST_BACKTRACE is set.
            let why = e.to_string();
            eprintln!(
                "skipped: no CUDA device ({})",
                why.lines().next().unwrap_or("")
            );
            None
        }
    }
}

/// max |a - b| / max |a|, both read back to the host in f32.
fn rel_err(a: &Tensor, b: &Tensor) -> anyhow::Result<f32> {
    let a = a.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let b = b.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let scale = a.abs()?.max_all()?.to_scalar::<f32>()?;
    anyhow::ensure!(scale > 0.0, "reference tensor is all zeros");
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()? / scale)
}

/// The small preset's policy on `dev` from `SEED`, with the zero-initialised output projections
/// drawn at random (as `pearl-runtime`'s tests do) so that the actions depend on every stage.
fn policy_on(
    cfg: &PearlConfig,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<(ParamStore, PearlPolicy)> {
    let store = ParamStore::new(SEED, trainable_sft);
    let policy = PearlPolicy::new(cfg, store.vb(dtype, dev))?;
    let mut rng = Rng::new(1);
    for (name, v) in store.vars() {
        if name.ends_with("out_proj.weight") {
            store.set_var(&name, &rng.randn(v.shape(), DType::F32, dev)?)?;
        }
    }
    Ok((store, policy))
}

fn input_on(
    cfg: &PearlConfig,
    batch: usize,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<PolicyInput> {
    let input = synthetic_input(cfg, batch, 12, &mut Rng::new(2), dev)?;
    Ok(PolicyInput {
        images: input.images.to_dtype(dtype)?,
        proprio: input.proprio.to_dtype(dtype)?,
        ..input
    })
}

fn forward(
    policy: &PearlPolicy,
    input: &PolicyInput,
    k: usize,
    train: bool,
) -> anyhow::Result<PolicyOutput> {
    let opts = ForwardOptions {
        k,
        train,
        plan_noise: true,
    };
    Ok(policy.forward(input, opts, &mut Rng::new(3))?)
}

#[test]
fn small_preset_forward_on_cuda_matches_the_cpu() -> anyhow::Result<()> {
    let Some(gpu) = cuda() else { return Ok(()) };
    let cfg = PearlConfig::small();
    let mut out = vec![];
    for dev in [&Device::Cpu, &gpu] {
        let (_store, policy) = policy_on(&cfg, DType::F32, dev)?;
        let input = input_on(&cfg, 2, DType::F32, dev)?;
        out.push(forward(&policy, &input, cfg.refine.k, false)?);
    }
    let (cpu, gpu) = (&out[0], &out[1]);
    let a = rel_err(&cpu.actions, &gpu.actions)?;
    let z = rel_err(&cpu.trace.z_final, &gpu.trace.z_final)?;
    eprintln!(
        "f32 CUDA vs CPU (K = {}): actions {a:.2e}, z_K {z:.2e}",
        cfg.refine.k
    );
    assert!(a <= F32_REL, "actions differ by {a} (relative)");
    assert!(z <= F32_REL, "z_K differs by {z} (relative)");
    Ok(())
}

#[test]
fn sft_step_on_cuda_matches_the_cpu() -> anyhow::Result<()> {
    let Some(gpu) = cuda() else { return Ok(()) };
    let cfg = PearlConfig::small();
    let (b, h, ad) = (2, cfg.action_head.horizon, cfg.action_head.action_dim);
    let mut runs = vec![];
    for dev in [&Device::Cpu, &gpu] {
        let (store, policy) = policy_on(&cfg, DType::F32, dev)?;
        let input = input_on(&cfg, b, DType::F32, dev)?;
        let target = Rng::new(4).randn((b, h, ad), DType::F32, dev)?;
        // bench's SFT step: 25 * action MSE through the differentiable ops and the frozen WM.
        let out = forward(&policy, &input, cfg.refine.k, true)?;
        let loss = (action_mse(&out.actions, &target)? * 25.0)?;
        let grads = loss.backward()?;
        let g: Vec<(String, Option<Tensor>)> = store
            .vars()
            .into_iter()
            .map(|(n, v)| {
                let g = grads.get(v.as_tensor()).map(|t| t.to_device(&Device::Cpu));
                (n, g.transpose())
            })
            .map(|(n, g)| g.map(|g| (n, g)))
            .collect::<candle_core::Result<_>>()?;
        runs.push((loss.to_scalar::<f32>()?, g));
    }
    let ((l_cpu, g_cpu), (l_gpu, g_gpu)) = (&runs[0], &runs[1]);
    let dl = (l_cpu - l_gpu).abs() / l_cpu.abs();
    assert!(dl <= F32_REL, "loss {l_cpu} (CPU) vs {l_gpu} (CUDA)");
    let names = |g: &[(String, Option<Tensor>)]| -> Vec<String> {
        g.iter()
            .filter(|(_, t)| t.is_some())
            .map(|(n, _)| n.clone())
            .collect()
    };
    assert_eq!(
        names(g_cpu),
        names(g_gpu),
        "the same parameters receive gradients"
    );
    let with_grad = names(g_cpu).len();
    assert!(
        with_grad > 100,
        "gradients reach the trainable tensors ({with_grad})"
    );
    let mut scale = 0f32;
    for (_, t) in g_cpu.iter().filter_map(|(n, t)| t.as_ref().map(|t| (n, t))) {
        scale = scale.max(t.abs()?.max_all()?.to_scalar::<f32>()?);
    }
    let mut worst = (0f32, String::new());
    for ((name, c), (_, g)) in g_cpu.iter().zip(g_gpu) {
        if let (Some(c), Some(g)) = (c, g) {
            let d = (c - g)?.abs()?.max_all()?.to_scalar::<f32>()? / scale;
            if d > worst.0 {
                worst = (d, name.clone());
            }
        }
    }
    eprintln!(
        "SFT step CUDA vs CPU: loss {dl:.2e}, worst gradient {:.2e} ({}), {with_grad} tensors",
        worst.0, worst.1
    );
    assert!(
        worst.0 <= GRAD_REL,
        "gradient of `{}` differs by {} (relative to the largest gradient)",
        worst.1,
        worst.0
    );
    Ok(())
}

#[test]
fn checkpoints_move_between_cuda_and_the_cpu() -> anyhow::Result<()> {
    let Some(gpu) = cuda() else { return Ok(()) };
    let cfg = PearlConfig::small();
    let cpu = Device::Cpu;
    for (src, dst) in [(&gpu, &cpu), (&cpu, &gpu)] {
        let tmp = tempfile::tempdir()?;
        let dir = tmp.path();
        let (store, policy) = policy_on(&cfg, DType::F32, src)?;
        let frozen = FrozenSources {
            init_seed: SEED,
            ..Default::default()
        };
        checkpoint::save(dir, &cfg, &store, &Manifest::new(1, frozen))?;
        // The file holds exactly the source device's numbers.
        let file = candle_core::safetensors::load(dir.join(WEIGHTS_FILE), &cpu)?;
        for (name, t) in store.trainable_tensors() {
            let saved = file
                .get(&name)
                .ok_or_else(|| anyhow::anyhow!("`{name}` not in the checkpoint"))?;
            let d = (t.to_device(&cpu)? - saved)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?;
            assert_eq!(
                d, 0.0,
                "`{name}` changed on its way from {src:?} to the file"
            );
        }
        let loaded = checkpoint::load(dir, Some(&cfg), |_| false, DType::F32, dst)?;
        let input_src = input_on(&cfg, 1, DType::F32, src)?;
        let input_dst = input_on(&cfg, 1, DType::F32, dst)?;
        let a_src = forward(&policy, &input_src, cfg.refine.k, false)?.actions;
        let a_dst = forward(&loaded.policy, &input_dst, cfg.refine.k, false)?.actions;
        let e = rel_err(&a_src, &a_dst)?;
        eprintln!("checkpoint {src:?} -> {dst:?}: actions {e:.2e}");
        assert!(
            e <= F32_REL,
            "{src:?} -> {dst:?}: actions differ by {e} (relative)"
        );
    }
    Ok(())
}

#[test]
fn bf16_forward_on_cuda_matches_bf16_on_the_cpu() -> anyhow::Result<()> {
    let Some(gpu) = cuda() else { return Ok(()) };
    // The configuration and forward of `pearl-model`'s bf16 test.
    let cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    let mut z = vec![];
    for (dev, dt) in [
        (&Device::Cpu, DType::F32),
        (&Device::Cpu, DType::BF16),
        (&gpu, DType::BF16),
    ] {
        let store = ParamStore::new(SEED, trainable_sft);
        let policy = PearlPolicy::new(&cfg, store.vb(dt, dev))?;
        let input = input_on(&cfg, 2, dt, dev)?;
        z.push(forward(&policy, &input, 2, true)?.trace.z_final);
    }
    let cpu_vs_gpu = rel_err(&z[1], &z[2])?;
    let f32_vs_gpu = rel_err(&z[0], &z[2])?;
    eprintln!("bf16 z_K: CUDA vs CPU bf16 {cpu_vs_gpu:.4}, CUDA bf16 vs CPU f32 {f32_vs_gpu:.4}");
    assert!(
        cpu_vs_gpu < BF16_REL,
        "CUDA bf16 vs CPU bf16: {cpu_vs_gpu} (relative)"
    );
    assert!(
        f32_vs_gpu < BF16_REL,
        "CUDA bf16 vs CPU f32: {f32_vs_gpu} (relative)"
    );
    Ok(())
}
