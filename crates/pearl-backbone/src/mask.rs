//! The prefix-LM attention mask of PearlVLA and the matching RoPE positions.

use candle_core::{Device, Result, Tensor};
use pearl_nn::attention::MASK_NEG;

/// Paper Sec. 3.2 (Latent Plan Initialization): the sequence `[BOS][vision][proprio][text]
/// [meta_query]` uses a prefix-LM mask. The multimodal prefix `[BOS][vision][proprio][text]`
/// (`prefix_len` positions) attends bidirectionally to itself; the `n_meta` meta-queries that
/// follow attend to the whole prefix and causally to earlier meta-queries and themselves;
/// prefix positions do not see the meta-queries.
///
/// `text_pad[b]` is the number of padding positions of sample `b`: text is the last prefix
/// segment, so they are prefix positions `prefix_len - text_pad[b] .. prefix_len`. Padded
/// positions are masked out as keys for every query (their own rows still see the real prefix,
/// so no row is empty). An empty `text_pad` means one unpadded sample.
///
/// Returns an additive f32 mask `(B, 1, T, T)`, `T = prefix_len + n_meta`, with 0 where a query
/// (row) may attend to a key (column) and [`MASK_NEG`] elsewhere.
pub fn prefix_lm_mask(
    prefix_len: usize,
    n_meta: usize,
    text_pad: &[usize],
    dev: &Device,
) -> Result<Tensor> {
    let pads: Vec<usize> = if text_pad.is_empty() {
        vec![0]
    } else {
        text_pad.to_vec()
    };
    let t = prefix_len + n_meta;
    let mut m = vec![MASK_NEG; pads.len() * t * t];
    for (b, &pad) in pads.iter().enumerate() {
        if pad >= prefix_len {
            candle_core::bail!("sample {b}: {pad} padding positions leave no real prefix (prefix length {prefix_len})");
        }
        let real = prefix_len - pad;
        for q in 0..t {
            let row = &mut m[(b * t + q) * t..(b * t + q + 1) * t];
            // Every query sees the real prefix.
            row[..real].iter_mut().for_each(|v| *v = 0.0);
            // Meta-query q sees meta-queries up to itself.
            if q >= prefix_len {
                row[prefix_len..=q].iter_mut().for_each(|v| *v = 0.0);
            }
        }
    }
    Tensor::from_vec(m, (pads.len(), 1, t, t), dev)
}

/// RoPE positions `(B, T)` that skip padding: each position is the number of real tokens before
/// it, so a sample's real tokens get the positions they would have without padding (pads share
/// the position of the next real token; they are never attended to).
pub fn positions_skipping_pads(
    prefix_len: usize,
    n_meta: usize,
    text_pad: &[usize],
    dev: &Device,
) -> Result<Tensor> {
    let pads: Vec<usize> = if text_pad.is_empty() {
        vec![0]
    } else {
        text_pad.to_vec()
    };
    let t = prefix_len + n_meta;
    let mut p = Vec::with_capacity(pads.len() * t);
    for &pad in &pads {
        let real = prefix_len.saturating_sub(pad);
        for i in 0..t {
            let before_pads = i.min(real);
            let after = i.saturating_sub(prefix_len);
            p.push((before_pads + after) as f32);
        }
    }
    Tensor::from_vec(p, (pads.len(), t), dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_structure_with_padding() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        // Prefix of 6 (BOS, 2 vision, 1 proprio, 2 text), 3 meta-queries; sample 1 pads 1 text slot.
        let (p, n) = (6, 3);
        let m = prefix_lm_mask(p, n, &[0, 1], &dev)?;
        assert_eq!(m.dims(), &[2, 1, 9, 9]);
        let m = m.squeeze(1)?.to_vec3::<f32>()?;
        for (b, pad) in [(0usize, 0usize), (1, 1)] {
            for (q, row) in m[b].iter().enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    let key_is_pad = k >= p - pad && k < p;
                    let allowed = if key_is_pad {
                        false
                    } else if k < p {
                        true // everyone sees the real prefix
                    } else {
                        q >= p && k <= q // meta keys: only later-or-same meta queries
                    };
                    let got = v == 0.0;
                    assert_eq!(got, allowed, "b {b} q {q} k {k}");
                    if !got {
                        assert!(v <= -1e8);
                    }
                }
            }
        }
        // Prefix never sees meta; first meta sees only itself among metas.
        assert_eq!(m[0][0][6], MASK_NEG);
        assert_eq!(m[0][6][6], 0.0);
        assert_eq!(m[0][6][7], MASK_NEG);
        assert_eq!(m[0][8][7], 0.0);
        assert!(prefix_lm_mask(3, 1, &[3], &dev).is_err());
        Ok(())
    }

    #[test]
    fn positions_skip_pads() -> anyhow::Result<()> {
        let p = positions_skipping_pads(4, 2, &[0, 2], &Device::Cpu)?.to_vec2::<f32>()?;
        assert_eq!(p[0], vec![0., 1., 2., 3., 4., 5.]);
        assert_eq!(p[1], vec![0., 1., 2., 2., 2., 3.]);
        Ok(())
    }
}
