//! The fused kernels' FLOP counter (its own test binary: the counter is process-wide, so no
//! other test may compute beside it).

use candle_core::{Device, Tensor};
use pearl_nn::fused::flops::gemm_flops;

#[test]
fn fused_linear_and_attention_count_their_matrix_products() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (2, 5, 12), &dev)?;
    let w = Tensor::randn(0f32, 1.0, (7, 12), &dev)?;
    let before = gemm_flops();
    let y = pearl_nn::fused::linear(&x, &w, None)?;
    assert_eq!(y.dims(), &[2, 5, 7]);
    assert_eq!(gemm_flops() - before, 2 * 10 * 7 * 12);

    // (batch 1, 3 heads, 4 queries, 6 keys, head width 8): Q K^T and P V per head.
    let q = Tensor::randn(0f32, 1.0, (1, 3, 4, 8), &dev)?;
    let k = Tensor::randn(0f32, 1.0, (1, 3, 6, 8), &dev)?;
    let v = Tensor::randn(0f32, 1.0, (1, 3, 6, 8), &dev)?;
    let before = gemm_flops();
    let o = pearl_nn::fused::attention_fused_only(&q, &k, &v, None, 0.5)?
        .ok_or_else(|| anyhow::anyhow!("the fused attention did not take these shapes"))?;
    assert_eq!(o.dims(), &[1, 3, 4, 8]);
    assert_eq!(gemm_flops() - before, 3 * (2 * 4 * 6 * 8 + 2 * 4 * 8 * 6));
    Ok(())
}
