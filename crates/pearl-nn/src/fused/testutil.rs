//! Shared test helpers: random inputs, weighted-sum losses, comparisons.

use crate::rng::Rng;
use candle_core::{DType, Device, Result, Tensor, Var};

pub fn randn(seed: u64, shape: &[usize], dtype: DType) -> Result<Tensor> {
    Rng::new(seed).randn(shape, dtype, &Device::Cpu)
}

/// Random inputs of the given shapes; input `k` is drawn with seed `seed + 10 * k`.
pub fn inputs(seed: u64, shapes: &[&[usize]], dtype: DType) -> Result<Vec<Tensor>> {
    shapes
        .iter()
        .enumerate()
        .map(|(k, s)| randn(seed + 10 * k as u64, s, dtype))
        .collect()
}

/// (B, T, D) shapes of the AdaLN kernel tests.
pub const BTD_SHAPES: &[(usize, usize, usize)] = &[(2, 3, 16), (1, 1, 7), (3, 5, 13), (1, 9, 1)];

/// One input list per [`BTD_SHAPES`] entry `i` (seed `i`, see [`inputs`]): input `k` is
/// (B, T, D) where `per_token[k]`, else (B, D).
pub fn btd_cases(dtype: DType, per_token: &[bool]) -> Result<Vec<Vec<Tensor>>> {
    let case = |(i, &(b, t, d)): (usize, &(usize, usize, usize))| {
        let shapes: Vec<Vec<usize>> = per_token
            .iter()
            .map(|&pt| if pt { vec![b, t, d] } else { vec![b, d] })
            .collect();
        let shapes: Vec<&[usize]> = shapes.iter().map(Vec::as_slice).collect();
        inputs(i as u64, &shapes, dtype)
    };
    BTD_SHAPES.iter().enumerate().map(case).collect()
}

/// Forward tolerance of [`compare`] (relative to the output's scale).
pub const FWD_TOL: f64 = 1e-5;
/// Gradient tolerance of [`compare`].
pub const GRAD_TOL: f64 = 1e-4;

/// Asserts `max_rel(a, b) < tol`.
pub fn assert_close(a: &Tensor, b: &Tensor, tol: f64) -> Result<()> {
    let e = max_rel(a, b)?;
    assert!(e < tol, "mismatch {e} (tolerance {tol})");
    Ok(())
}

/// max |a - b| / max(max |a|, max |b|, 1e-6): error relative to the tensors' scale.
pub fn max_rel(a: &Tensor, b: &Tensor) -> Result<f64> {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let b = b.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let scale = a
        .iter()
        .chain(b.iter())
        .fold(1e-6f64, |m, v| m.max(v.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    Ok(diff / scale)
}

/// Compares forward values and the gradients of every input of `fused` and `composite`
/// (both applied to the same `Var`s) under the loss `sum(out * r)` with random `r`: forward
/// within [`FWD_TOL`], gradients within [`GRAD_TOL`].
pub fn compare(
    inputs: &[Tensor],
    fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    composite: &dyn Fn(&[Tensor]) -> Result<Tensor>,
) -> Result<()> {
    let vars: Vec<Var> = inputs.iter().map(Var::from_tensor).collect::<Result<_>>()?;
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fused(&ts)?;
    let yc = composite(&ts)?;
    let e = max_rel(&yf, &yc)?;
    assert!(e < FWD_TOL, "forward mismatch {e}");
    let r = randn(99, yf.dims(), yf.dtype())?;
    let gf = (&yf * &r)?.sum_all()?.backward()?;
    let gc = (&yc * &r)?.sum_all()?.backward()?;
    for (i, t) in ts.iter().enumerate() {
        let a = gf.get(t).expect("fused: missing gradient");
        let b = gc.get(t).expect("composite: missing gradient");
        let e = max_rel(a, b)?;
        assert!(
            e < GRAD_TOL,
            "gradient of input {i} {:?} mismatch {e}",
            t.dims()
        );
    }
    Ok(())
}

/// Central-difference check in f64 of every input of `f` under `sum(f(x) * r)`.
pub fn finite_diff(inputs: &[Tensor], f: &dyn Fn(&[Tensor]) -> Result<Tensor>) -> Result<()> {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(&t.to_dtype(DType::F64)?))
        .collect::<Result<_>>()?;
    let ts = || -> Vec<Tensor> { vars.iter().map(|v| v.as_tensor().clone()).collect() };
    let r = randn(77, f(&ts())?.dims(), DType::F64)?;
    let loss = || -> Result<Tensor> { (f(&ts())? * &r)?.sum_all() };
    for (i, v) in vars.iter().enumerate() {
        let c = crate::gradcheck::check_var(&format!("input{i}"), v, 12, 1e-5, &loss)?;
        assert!(c.max_rel_err < 1e-5, "input {i}: {c:?}");
    }
    Ok(())
}
