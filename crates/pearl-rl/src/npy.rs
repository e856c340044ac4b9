//! Minimal NumPy `.npy` (format 1.0 / 2.0) codec for C-order arrays: what Robometer's
//! `/evaluate_batch_npy` reads with `np.load` (frames as `uint8` `(T, H, W, 3)`).

/// Element data of a decoded array.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

/// A decoded C-order array.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

const MAGIC: &[u8] = b"\x93NUMPY";

fn header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + u16 length (2) + header + '\n' must be a multiple of 64.
    let unpadded = 10 + h.len() + 1;
    h.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    h.push('\n');
    let mut out = Vec::with_capacity(10 + h.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out
}

/// Encode a C-order `uint8` array of `shape`.
pub fn encode_u8(shape: &[usize], data: &[u8]) -> anyhow::Result<Vec<u8>> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        anyhow::bail!(
            "npy: shape {shape:?} needs {n} elements, got {}",
            data.len()
        );
    }
    let mut out = header("|u1", shape);
    out.extend_from_slice(data);
    Ok(out)
}

/// Encode a C-order little-endian `float32` array of `shape`.
pub fn encode_f32(shape: &[usize], data: &[f32]) -> anyhow::Result<Vec<u8>> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        anyhow::bail!(
            "npy: shape {shape:?} needs {n} elements, got {}",
            data.len()
        );
    }
    let mut out = header("<f4", shape);
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Ok(out)
}

fn dict_value<'a>(h: &'a str, key: &str) -> anyhow::Result<&'a str> {
    let pat = format!("'{key}':");
    let i = h
        .find(&pat)
        .ok_or_else(|| anyhow::anyhow!("npy header has no `{key}`: {h}"))?;
    Ok(h[i + pat.len()..].trim_start())
}

/// Decode a `.npy` file holding a C-order `uint8` or little-endian `float32` array.
pub fn decode(bytes: &[u8]) -> anyhow::Result<NpyArray> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        anyhow::bail!("not a .npy file (bad magic)");
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => anyhow::bail!("unsupported .npy version {v}"),
    };
    let end = start + hlen;
    if bytes.len() < end {
        anyhow::bail!(".npy header truncated");
    }
    let h = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| anyhow::anyhow!(".npy header is not text"))?;
    let descr = dict_value(h, "descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or_else(|| anyhow::anyhow!("bad npy descr in {h}"))?;
    if !dict_value(h, "fortran_order")?.starts_with("False") {
        anyhow::bail!("Fortran-order .npy arrays are not supported");
    }
    let shape_s = dict_value(h, "shape")?;
    let shape_s = shape_s
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| anyhow::anyhow!("bad npy shape in {h}"))?;
    let shape = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| anyhow::anyhow!("bad npy dim `{s}`"))
        })
        .collect::<anyhow::Result<Vec<usize>>>()?;
    let n: usize = shape.iter().product();
    let body = &bytes[end..];
    let data = match descr {
        "|u1" | "<u1" | "u1" => {
            if body.len() != n {
                anyhow::bail!(
                    ".npy body has {} bytes, shape {shape:?} needs {n}",
                    body.len()
                );
            }
            NpyData::U8(body.to_vec())
        }
        "<f4" => {
            if body.len() != 4 * n {
                anyhow::bail!(
                    ".npy body has {} bytes, shape {shape:?} needs {}",
                    body.len(),
                    4 * n
                );
            }
            NpyData::F32(
                body.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            )
        }
        other => anyhow::bail!("unsupported npy dtype `{other}`"),
    };
    Ok(NpyArray { shape, data })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_header_alignment() -> anyhow::Result<()> {
        let data: Vec<u8> = (0..24).collect();
        let b = encode_u8(&[2, 2, 2, 3], &data)?;
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hlen])?;
        assert!(h.starts_with("{'descr': '|u1', 'fortran_order': False, 'shape': (2, 2, 2, 3), }"));
        assert!(h.ends_with('\n'));
        let a = decode(&b)?;
        assert_eq!(a.shape, vec![2, 2, 2, 3]);
        assert_eq!(a.data, NpyData::U8(data));
        let f = decode(&encode_f32(&[3], &[1.0, -2.5, 3.0])?)?;
        assert_eq!(
            (f.shape, f.data),
            (vec![3], NpyData::F32(vec![1.0, -2.5, 3.0]))
        );
        assert!(decode(b"garbage").is_err());
        assert!(decode(&b[..b.len() - 1]).is_err(), "truncated body");
        assert!(encode_u8(&[2, 2], &[0; 3]).is_err());
        Ok(())
    }
}
