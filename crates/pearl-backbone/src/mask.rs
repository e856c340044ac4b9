//! The prefix-LM attention mask of PearlVLA and the matching RoPE positions.

use candle_core::{Device, Result, Tensor};
use pearl_nn::attention::MASK_NEG;

/// The layout of a batch's `[BOS][vision][proprio][text][meta_query]` sequences: a multimodal
/// prefix of `prefix_len` positions whose last segment (text) ends in each sample's padding,
/// then `n_meta` meta-queries.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PrefixLayout {
    pub prefix_len: usize,
    pub n_meta: usize,
    /// Padding positions of each sample (at least one sample).
    pads: Vec<usize>,
}

impl PrefixLayout {
    /// `text_pad[b]` is the number of padding positions of sample `b`: prefix positions
    /// `prefix_len - text_pad[b] .. prefix_len`. An empty `text_pad` means one unpadded sample.
    pub fn new(prefix_len: usize, n_meta: usize, text_pad: &[usize]) -> Self {
        let pads = if text_pad.is_empty() {
            vec![0]
        } else {
            text_pad.to_vec()
        };
        Self {
            prefix_len,
            n_meta,
            pads,
        }
    }

    /// Sequence length `T = prefix_len + n_meta`.
    pub fn seq_len(&self) -> usize {
        self.prefix_len + self.n_meta
    }

    /// Paper Sec. 3.2 (Latent Plan Initialization): the prefix-LM mask. The multimodal prefix
    /// `[BOS][vision][proprio][text]` attends bidirectionally to itself; the meta-queries that
    /// follow attend to the whole prefix and causally to earlier meta-queries and themselves;
    /// prefix positions do not see the meta-queries. Padded positions are masked out as keys for
    /// every query (their own rows still see the real prefix, so no row is empty).
    ///
    /// Returns an additive f32 mask `(B, 1, T, T)` with 0 where a query (row) may attend to a
    /// key (column) and [`MASK_NEG`] elsewhere.
    pub fn mask(&self, dev: &Device) -> Result<Tensor> {
        let (p, t) = (self.prefix_len, self.seq_len());
        let mut m = vec![MASK_NEG; self.pads.len() * t * t];
        for (b, &pad) in self.pads.iter().enumerate() {
            if pad >= p {
                candle_core::bail!(
                    "sample {b}: {pad} padding positions leave no real prefix (prefix length {p})"
                );
            }
            let real = p - pad;
            for q in 0..t {
                let row = &mut m[(b * t + q) * t..(b * t + q + 1) * t];
                // Every query sees the real prefix.
                row[..real].iter_mut().for_each(|v| *v = 0.0);
                // Meta-query q sees meta-queries up to itself.
                if q >= p {
                    row[p..=q].iter_mut().for_each(|v| *v = 0.0);
                }
            }
        }
        Tensor::from_vec(m, (self.pads.len(), 1, t, t), dev)
    }

    /// RoPE positions `(B, T)` that skip padding: each position is the number of real tokens
    /// before it, so a sample's real tokens get the positions they would have without padding
    /// (pads share the position of the next real token; they are never attended to).
    pub fn positions(&self, dev: &Device) -> Result<Tensor> {
        let (p, t) = (self.prefix_len, self.seq_len());
        let mut out = Vec::with_capacity(self.pads.len() * t);
        for &pad in &self.pads {
            let real = p.saturating_sub(pad);
            for i in 0..t {
                let before_pads = i.min(real);
                let after = i.saturating_sub(p);
                out.push((before_pads + after) as f32);
            }
        }
        Tensor::from_vec(out, (self.pads.len(), t), dev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_structure_with_padding() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        // Prefix of 6 (BOS, 2 vision, 1 proprio, 2 text), 3 meta-queries; sample 1 pads 1 text slot.
        let (p, n) = (6, 3);
        let m = PrefixLayout::new(p, n, &[0, 1]).mask(&dev)?;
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
        assert!(PrefixLayout::new(3, 1, &[3]).mask(&dev).is_err());
        Ok(())
    }

    #[test]
    fn positions_skip_pads() -> anyhow::Result<()> {
        let p = PrefixLayout::new(4, 2, &[0, 2])
            .positions(&Device::Cpu)?
            .to_vec2::<f32>()?;
        assert_eq!(p[0], vec![0., 1., 2., 3., 4., 5.]);
        assert_eq!(p[1], vec![0., 1., 2., 2., 2., 3.]);
        Ok(())
    }
}
