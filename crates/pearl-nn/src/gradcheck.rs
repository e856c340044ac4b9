//! Finite-difference gradient checks: candle's fused ops drop gradients silently, so every
//! trainable module is checked against central differences (run the model in f64).

use candle_core::{Result, Tensor, Var};

/// Outcome of checking one parameter.
#[derive(Debug, Clone)]
pub struct GradCheck {
    pub name: String,
    pub analytic: Vec<f64>,
    pub numeric: Vec<f64>,
    /// max |a - n| / max(|a|, |n|, floor)
    pub max_rel_err: f64,
}

/// Compare autograd against central differences for `n_coords` entries of `var`
/// (spread evenly through the tensor). `loss` must rebuild the graph from current weights.
pub fn check_var(
    name: &str,
    var: &Var,
    n_coords: usize,
    eps: f64,
    loss: &dyn Fn() -> Result<Tensor>,
) -> Result<GradCheck> {
    let l = loss()?;
    let grads = l.backward()?;
    let g = grads
        .get(var.as_tensor())
        .ok_or_else(|| candle_core::Error::Msg(format!("no gradient reached `{name}`")))?
        .flatten_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_vec1::<f64>()?;
    let orig = var
        .as_tensor()
        .flatten_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_vec1::<f64>()?;
    let n = orig.len();
    let step = (n / n_coords.max(1)).max(1);
    let mut analytic = vec![];
    let mut numeric = vec![];
    let mut worst: f64 = 0.0;
    for idx in (0..n).step_by(step).take(n_coords) {
        let f = |delta: f64| -> Result<f64> {
            let mut w = orig.clone();
            w[idx] += delta;
            var.set(&Tensor::from_vec(w, var.shape(), var.device())?.to_dtype(var.dtype())?)?;
            loss()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()
        };
        let num = (f(eps)? - f(-eps)?) / (2.0 * eps);
        let a = g[idx];
        // The floor is the finite differences' own noise: a loss of order 1 in f64 differenced
        // at eps 1e-6 is exact to ~1e-10, so a gradient that is zero in exact arithmetic (a key
        // bias under softmax) reads as +-1e-10 numerically, which a 1e-6 floor would call a
        // 1e-4 relative error.
        let rel = (a - num).abs() / a.abs().max(num.abs()).max(1e-5);
        worst = worst.max(rel);
        analytic.push(a);
        numeric.push(num);
    }
    var.set(&Tensor::from_vec(orig, var.shape(), var.device())?.to_dtype(var.dtype())?)?;
    Ok(GradCheck {
        name: name.to_string(),
        analytic,
        numeric,
        max_rel_err: worst,
    })
}

/// Names of `vars` whose gradient is missing, non-finite or identically zero.
pub fn dead_gradients(loss: &Tensor, vars: &[(String, Var)]) -> Result<Vec<String>> {
    let grads = loss.backward()?;
    let mut dead = vec![];
    for (name, v) in vars {
        match grads.get(v.as_tensor()) {
            None => dead.push(format!("{name} (no gradient)")),
            Some(g) => {
                let g = g
                    .flatten_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec1::<f64>()?;
                if g.iter().any(|x| !x.is_finite()) {
                    dead.push(format!("{name} (non-finite)"));
                } else if g.iter().all(|x| *x == 0.0) {
                    dead.push(format!("{name} (all zero)"));
                }
            }
        }
    }
    Ok(dead)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::store::ParamStore;
    use crate::transformer::EncoderBlock;
    use candle_core::{DType, Device};

    #[test]
    fn encoder_block_gradients_match_finite_differences() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let s = ParamStore::all_trainable(5);
        let block = EncoderBlock::new(8, 2, 2, s.vb(DType::F64, &dev).pp("blk"))?;
        let x = Rng::new(1).randn((2, 3, 8), DType::F64, &dev)?;
        let loss = || block.forward_t(&x, None, true)?.sqr()?.mean_all();
        let vars = s.vars();
        assert!(dead_gradients(&loss()?, &vars)?.is_empty());
        for (name, var) in &vars {
            let c = check_var(name, var, 3, 1e-5, &loss)?;
            assert!(c.max_rel_err < 1e-4, "{name}: {c:?}");
        }
        Ok(())
    }
}
