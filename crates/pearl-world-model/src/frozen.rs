//! `x @ W^T` for a frozen `W` whose backward computes only the input gradient.
//!
//! candle's matmul backward always computes both operand gradients, also for a plain (frozen)
//! weight tensor, so a frozen world model inside SFT pays a weight-gradient matmul per linear
//! layer that nobody reads. This custom op (CPU, f32/f64) records `dL/dx = dL/dy @ W` only;
//! elsewhere the ordinary matmul is used.

use candle_core::{Module, Result, Tensor};
pub use pearl_nn::linear::frozen_matmul_t;
use pearl_nn::linear::Linear;

/// A `pearl_nn::linear::Linear` (no LoRA) evaluated with [`frozen_matmul_t`].
#[derive(Clone, Debug)]
pub struct FrozenAwareLinear(pub Linear);

impl Module for FrozenAwareLinear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use candle_core::{DType, Device};
    use pearl_nn::linear::matmul_t;
    use pearl_nn::rng::Rng;

    #[test]
    fn same_value_and_input_gradient_as_matmul() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let w = rng.randn((5, 4), DType::F64, &dev)?;
        let x = Var::from_tensor(&rng.randn((2, 3, 4), DType::F64, &dev)?)?;
        let r = rng.randn((2, 3, 5), DType::F64, &dev)?;
        let a = frozen_matmul_t(x.as_tensor(), &w)?;
        let b = matmul_t(x.as_tensor(), &w)?;
        assert!((&a - &b)?.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
        let ga = a.mul(&r)?.sum_all()?.backward()?;
        let gb = b.mul(&r)?.sum_all()?.backward()?;
        let d = (ga.get(x.as_tensor()).unwrap() - gb.get(x.as_tensor()).unwrap())?;
        assert!(d.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
        assert!(
            ga.get(&w).is_none(),
            "no gradient computed for the frozen weight"
        );
        Ok(())
    }
}
