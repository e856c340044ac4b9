//! A few hundred steps of the learned scorer on synthetic episodes (a bright square moving
//! right or down; its position along the motion is the progress) cut the loss substantially,
//! rank forward sequences above reversed ones, and respond to the instruction.

use candle_core::{DType, Device};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_rl::learned::recipe::{sample_batch, sample_sequence, Episode, RecipeConfig, SampleKind};
use pearl_rl::learned::{LearnedScorer, LearnedScorerConfig};
use pearl_rl::reward::process_rewards;
use pearl_rl::{FrameRgb, RewardScorer};

const S: usize = 16;
const SQ: usize = 4;
const LEN: usize = 13; // square positions 0..=12
const RIGHT: &str = "push the square to the right";
const DOWN: &str = "push the square down";

fn square_frame(x: usize, y: usize, rng: &mut Rng) -> FrameRgb {
    let mut d = vec![0u8; S * S * 3];
    for py in 0..S {
        for px in 0..S {
            let inside = (x..x + SQ).contains(&px) && (y..y + SQ).contains(&py);
            for c in 0..3 {
                let base = if inside {
                    230.0
                } else {
                    30.0 + 10.0 * c as f32
                };
                let v = base + 12.0 * (rng.uniform_f32() - 0.5);
                d[(py * S + px) * 3 + c] = v.clamp(0.0, 255.0) as u8;
            }
        }
    }
    FrameRgb::new(S, S, d).expect("frame")
}

fn episode(task: &str, rng: &mut Rng) -> Episode {
    let other = rng.below(S - SQ + 1);
    let frames = (0..LEN)
        .map(|t| {
            if task == RIGHT {
                square_frame(t, other, rng)
            } else {
                square_frame(other, t, rng)
            }
        })
        .collect();
    Episode {
        task: task.into(),
        frames,
    }
}

#[test]
fn training_cuts_the_loss_and_ranks_forward_above_reversed() -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let dev = Device::Cpu;
    let mut rng = Rng::new(17);
    let train: Vec<Episode> = (0..16)
        .map(|i| episode(if i % 2 == 0 { RIGHT } else { DOWN }, &mut rng))
        .collect();
    let held: Vec<Episode> = (0..8)
        .map(|i| episode(if i % 2 == 0 { RIGHT } else { DOWN }, &mut rng))
        .collect();
    let cfg = RecipeConfig::default();

    let store = ParamStore::all_trainable(5);
    let model = LearnedScorer::new(LearnedScorerConfig::small(), store.vb(DType::F32, &dev))?;
    let vars = store.vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 5e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;

    let eval = model.batch(&sample_batch(&held, 128, &cfg, &mut Rng::new(99))?)?;
    let before = model.batch_loss(&eval)?;
    for _ in 0..300 {
        let b = model.batch(&sample_batch(&train, 32, &cfg, &mut rng)?)?;
        model.train_step(&mut opt, &b)?;
    }
    let after = model.batch_loss(&eval)?;
    let (lb, la) = (
        before.total.to_scalar::<f32>()?,
        after.total.to_scalar::<f32>()?,
    );
    eprintln!(
        "held-out loss {lb:.4} -> {la:.4} (progress MSE {:.4} -> {:.4}, success BCE {:.4} -> {:.4}); {:?}",
        before.progress_mse, after.progress_mse, before.success_bce, after.success_bce, t0.elapsed()
    );
    assert!(la < 0.5 * lb, "loss {lb} -> {la}");
    assert!(
        after.progress_mse < 0.7 * before.progress_mse,
        "progress MSE {} -> {}",
        before.progress_mse,
        after.progress_mse
    );

    // Process reward (final frame progress + 0.2 success) of forward vs reversed windows of
    // the same frames, on held-out episodes.
    let mut wins = 0;
    let mut total = 0;
    let mut own = 0.0;
    let mut swapped = 0.0;
    let mut r2 = Rng::new(123);
    for e in 0..held.len() {
        for _ in 0..10 {
            let fwd = sample_sequence(&held, e, SampleKind::Positive, &cfg, &mut r2)?;
            let mut rev = fwd.frames.clone();
            rev.reverse();
            let wrong = if held[e].task == RIGHT { DOWN } else { RIGHT };
            let s = model.score(
                &[fwd.frames.clone(), rev, fwd.frames.clone()],
                &[
                    fwd.instruction.clone(),
                    fwd.instruction.clone(),
                    wrong.to_string(),
                ],
            )?;
            let r = process_rewards(&s, 3, 0.2)?;
            wins += usize::from(r[0] > r[1]);
            total += 1;
            own += r[0];
            swapped += r[2];
        }
    }
    eprintln!(
        "forward > reversed in {wins}/{total}; mean reward own instruction {:.3}, other task's {:.3}",
        own / total as f32,
        swapped / total as f32
    );
    assert!(wins as f32 >= 0.9 * total as f32, "{wins}/{total}");
    assert!(
        own > swapped + 0.1 * total as f32,
        "instruction matters: {own} vs {swapped}"
    );
    Ok(())
}
