//! Turning a request map into an [`Observation`]: key mapping, validation, image resizing,
//! and the per-session proprio history.

use std::collections::VecDeque;

use crate::error::BadRequest;
use crate::types::{ImageU8, Observation, PolicyInput, ServerMetadata};
use crate::wire::{DType, Field, NdArray};

/// Keys read for the state, in priority order.
pub const STATE_KEYS: &[&str] = &["observation/state", "state", "observation.state", "proprio"];
/// Keys read for an explicit history (`history x state_dim`, oldest first).
pub const HISTORY_KEYS: &[&str] = &[
    "observation/state_history",
    "state_history",
    "history",
    "observation.state_history",
];
/// Keys read for the instruction, in priority order.
pub const PROMPT_KEYS: &[&str] = &["prompt", "instruction", "task", "language_instruction"];
/// Longest accepted prompt, in bytes.
pub const MAX_PROMPT_BYTES: usize = 4096;

/// The keys accepted for camera `index` named `name`, in priority order. Camera 0 also
/// answers to the generic third-person names; a camera whose name contains `wrist` also
/// takes any other key containing `wrist` (OpenVLA-OFT's convention), matched last.
pub fn camera_keys(index: usize, name: &str) -> Vec<String> {
    let mut keys = vec![
        format!("observation/{name}"),
        name.to_string(),
        format!("observation.images.{name}"),
        format!("observation/images/{name}"),
    ];
    if index == 0 {
        for k in [
            "observation/image",
            "image",
            "full_image",
            "observation.image",
            "observation.images.image",
        ] {
            keys.push(k.to_string());
        }
    }
    if name.contains("wrist") {
        for k in [
            "observation/wrist_image",
            "wrist_image",
            "observation.images.wrist_image",
        ] {
            keys.push(k.to_string());
        }
    }
    let mut seen = std::collections::HashSet::new();
    keys.retain(|k| seen.insert(k.clone()));
    keys
}

/// Limits applied while parsing.
#[derive(Clone, Copy, Debug)]
pub struct ParseLimits {
    /// Largest accepted image side (height or width) before resizing.
    pub max_image_side: usize,
}

/// A parsed request: the observation plus session control fields.
#[derive(Clone, Debug, PartialEq)]
pub struct Request {
    pub obs: Observation,
    /// `reset: true`: start a new episode (clear the history) before this step.
    pub reset: bool,
    /// HTTP only: which history to use.
    pub session_id: Option<String>,
}

fn find<'a>(map: &'a [(String, Field)], keys: &[&str]) -> Option<(&'a str, &'a Field)> {
    keys.iter().find_map(|k| {
        map.iter()
            .find(|(mk, _)| mk == k)
            .map(|(mk, v)| (mk.as_str(), v))
    })
}

fn numbers(key: &str, f: &Field) -> Result<(Vec<usize>, Vec<f64>), BadRequest> {
    match f {
        Field::Array(a) => {
            if matches!(a.dtype, DType::Bool) {
                return Err(BadRequest::new(format!(
                    "`{key}` must be a float array, got dtype {}",
                    a.dtype_str
                )));
            }
            Ok((a.shape.clone(), a.to_f64()?))
        }
        Field::List(items) => {
            // A flat list of numbers, or a list of flat lists (rows of equal length).
            if items.iter().all(|x| matches!(x, Field::Num(_))) {
                let v = items
                    .iter()
                    .map(|x| match x {
                        Field::Num(n) => *n,
                        _ => f64::NAN,
                    })
                    .collect::<Vec<_>>();
                return Ok((vec![v.len()], v));
            }
            let mut out = Vec::new();
            let mut cols = None;
            for row in items {
                let Field::List(r) = row else {
                    return Err(BadRequest::new(format!(
                        "`{key}` must be numbers or rows of numbers, found a {}",
                        row.kind()
                    )));
                };
                if *cols.get_or_insert(r.len()) != r.len() {
                    return Err(BadRequest::new(format!("`{key}` rows differ in length")));
                }
                for x in r {
                    match x {
                        Field::Num(n) => out.push(*n),
                        other => {
                            return Err(BadRequest::new(format!(
                                "`{key}` must hold numbers, found a {}",
                                other.kind()
                            )))
                        }
                    }
                }
            }
            Ok((vec![items.len(), cols.unwrap_or(0)], out))
        }
        other => Err(BadRequest::new(format!(
            "`{key}` must be an array of numbers, got a {}",
            other.kind()
        ))),
    }
}

fn finite_f32(key: &str, v: &[f64]) -> Result<Vec<f32>, BadRequest> {
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            let y = x as f32;
            if y.is_finite() {
                Ok(y)
            } else {
                Err(BadRequest::new(format!(
                    "`{key}` element {i} is not finite ({x})"
                )))
            }
        })
        .collect()
}

fn parse_state(key: &str, f: &Field, dim: usize) -> Result<Vec<f32>, BadRequest> {
    let (shape, v) = numbers(key, f)?;
    let ok_shape = shape == [dim] || shape == [1, dim];
    if !ok_shape {
        return Err(BadRequest::new(format!(
            "`{key}` must have shape [{dim}] (state_dim), got {shape:?}"
        )));
    }
    finite_f32(key, &v)
}

fn parse_history(
    key: &str,
    f: &Field,
    steps: usize,
    dim: usize,
) -> Result<Vec<Vec<f32>>, BadRequest> {
    let (shape, v) = numbers(key, f)?;
    if shape != [steps, dim] {
        return Err(BadRequest::new(format!(
            "`{key}` must have shape [{steps}, {dim}] (history, state_dim), got {shape:?}"
        )));
    }
    let v = finite_f32(key, &v)?;
    Ok(v.chunks(dim).map(|c| c.to_vec()).collect())
}

fn parse_image(
    key: &str,
    a: &NdArray,
    size: usize,
    lim: ParseLimits,
) -> Result<ImageU8, BadRequest> {
    if a.dtype != DType::U8 {
        return Err(BadRequest::new(format!(
            "image `{key}` must be uint8 (|u1) HWC, got dtype {}",
            a.dtype_str
        )));
    }
    let (h, w) = match a.shape.as_slice() {
        [h, w, 3] => (*h, *w),
        [1, h, w, 3] => (*h, *w),
        s => {
            return Err(BadRequest::new(format!(
                "image `{key}` must have shape [H, W, 3] (HWC RGB), got {s:?}"
            )))
        }
    };
    if h == 0 || w == 0 || h > lim.max_image_side || w > lim.max_image_side {
        return Err(BadRequest::new(format!(
            "image `{key}` is {h}x{w}; each side must be 1..={}",
            lim.max_image_side
        )));
    }
    let img = ImageU8 {
        height: h,
        width: w,
        data: a.data.clone(),
    };
    resize(&img, size, size)
}

/// Resizes to `out_h x out_w` with the training pipeline's resize
/// ([`pearl_data::augment::resize_rgb`], the `image` crate's `Triangle` filter), so a frame the
/// server resizes has the pixels a training sample of the same frame has. Identity when the
/// sizes match. Refuses an image whose buffer is not `height * width * 3` bytes.
pub fn resize(img: &ImageU8, out_h: usize, out_w: usize) -> Result<ImageU8, BadRequest> {
    if img.height == out_h && img.width == out_w {
        return Ok(img.clone());
    }
    let side = |n: usize| u32::try_from(n).ok();
    let bytes = img
        .height
        .checked_mul(img.width)
        .and_then(|v| v.checked_mul(3));
    let rgb = match (side(img.width), side(img.height), side(out_w), side(out_h)) {
        (Some(w), Some(h), Some(_), Some(_)) if bytes == Some(img.data.len()) => {
            image::RgbImage::from_raw(w, h, img.data.clone())
        }
        _ => None,
    }
    .ok_or_else(|| {
        BadRequest::new(format!(
            "image buffer of {} bytes does not hold {}x{}x3",
            img.data.len(),
            img.height,
            img.width
        ))
    })?;
    let out = pearl_data::augment::resize_rgb(&rgb, out_w as u32, out_h as u32);
    Ok(ImageU8 {
        height: out_h,
        width: out_w,
        data: out.into_raw(),
    })
}

/// Reads an observation from a request map (openpi or OFT keys, see `docs/serving.md`).
pub fn parse_request(
    map: &[(String, Field)],
    meta: &ServerMetadata,
    lim: ParseLimits,
) -> Result<Request, BadRequest> {
    let mut images = Vec::with_capacity(meta.cameras.len());
    for (i, cam) in meta.cameras.iter().enumerate() {
        let keys = camera_keys(i, cam);
        let key_refs: Vec<&str> = keys.iter().map(|s| s.as_str()).collect();
        let mut found = find(map, &key_refs);
        if found.is_none() && cam.contains("wrist") {
            // OpenVLA-OFT: any key containing "wrist".
            let mut wrist: Vec<&(String, Field)> =
                map.iter().filter(|(k, _)| k.contains("wrist")).collect();
            wrist.sort_by(|a, b| a.0.cmp(&b.0));
            found = wrist.first().map(|(k, v)| (k.as_str(), v));
        }
        let Some((key, f)) = found else {
            return Err(BadRequest::new(format!(
                "missing image for camera `{cam}`: send one of {keys:?}"
            )));
        };
        let Field::Array(a) = f else {
            return Err(BadRequest::new(format!(
                "image `{key}` must be a numpy uint8 array, got a {}",
                f.kind()
            )));
        };
        images.push(parse_image(key, a, meta.image_size, lim)?);
    }

    let state = match find(map, STATE_KEYS) {
        Some((k, f)) => Some(parse_state(k, f, meta.state_dim)?),
        None => None,
    };
    let history = match find(map, HISTORY_KEYS) {
        Some((k, f)) => Some(parse_history(k, f, meta.history, meta.state_dim)?),
        None => None,
    };
    let state = match (state, &history) {
        (Some(s), Some(h)) => {
            let last = h.last().map(|r| r.as_slice()).unwrap_or(&[]);
            if last != s.as_slice() {
                return Err(BadRequest::new(
                    "`state` must equal the last row of the explicit history".to_string(),
                ));
            }
            s
        }
        (Some(s), None) => s,
        (None, Some(h)) => h.last().cloned().unwrap_or_default(),
        (None, None) => {
            return Err(BadRequest::new(format!(
                "missing state: send one of {STATE_KEYS:?} ({} floats)",
                meta.state_dim
            )))
        }
    };

    let prompt = match find(map, PROMPT_KEYS) {
        Some((_, Field::Str(s))) if s.len() <= MAX_PROMPT_BYTES => s.clone(),
        Some((k, Field::Str(_))) => {
            return Err(BadRequest::new(format!(
                "`{k}` is longer than {MAX_PROMPT_BYTES} bytes"
            )))
        }
        Some((_, Field::Bytes(b))) => String::from_utf8(b.clone())
            .map_err(|_| BadRequest::new("prompt bytes are not UTF-8".to_string()))?,
        Some((k, f)) => {
            return Err(BadRequest::new(format!(
                "`{k}` must be a string, got a {}",
                f.kind()
            )))
        }
        None => {
            return Err(BadRequest::new(format!(
                "missing instruction: send one of {PROMPT_KEYS:?}"
            )))
        }
    };
    if prompt.len() > MAX_PROMPT_BYTES {
        return Err(BadRequest::new(format!(
            "prompt is longer than {MAX_PROMPT_BYTES} bytes"
        )));
    }

    let reset = match find(map, &["reset"]) {
        None | Some((_, Field::Nil)) => false,
        Some((_, Field::Bool(b))) => *b,
        Some((_, f)) => {
            return Err(BadRequest::new(format!(
                "`reset` must be a bool, got a {}",
                f.kind()
            )))
        }
    };
    let session_id = match find(map, &["session_id"]) {
        None | Some((_, Field::Nil)) => None,
        Some((_, Field::Str(s))) if s.len() <= 256 => Some(s.clone()),
        Some((_, Field::Num(n))) if n.is_finite() => Some(format!("{n}")),
        Some(_) => {
            return Err(BadRequest::new(
                "`session_id` must be a string of at most 256 bytes".to_string(),
            ))
        }
    };

    Ok(Request {
        obs: Observation {
            images,
            state,
            history,
            prompt,
        },
        reset,
        session_id,
    })
}

/// The proprio history of one session (a websocket connection or an HTTP `session_id`).
#[derive(Clone, Debug, Default)]
pub struct History {
    steps: usize,
    rows: VecDeque<Vec<f32>>,
}

impl History {
    pub fn new(steps: usize) -> Self {
        Self {
            steps,
            rows: VecDeque::with_capacity(steps),
        }
    }

    /// Forget the episode.
    pub fn reset(&mut self) {
        self.rows.clear();
    }

    /// Steps seen since the last reset, capped at the history length.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Records this step and returns the `steps` rows the policy reads (oldest first, the
    /// current state last). The first state of an episode fills the whole window, as in
    /// training. An explicit history replaces the window.
    pub fn step(&mut self, state: &[f32], explicit: Option<&[Vec<f32>]>) -> Vec<Vec<f32>> {
        if let Some(h) = explicit {
            self.rows = h.iter().cloned().collect();
        } else if self.rows.is_empty() {
            self.rows = std::iter::repeat_n(state.to_vec(), self.steps).collect();
        } else {
            if self.rows.len() == self.steps {
                self.rows.pop_front();
            }
            self.rows.push_back(state.to_vec());
        }
        self.rows.iter().cloned().collect()
    }
}

/// Builds the batcher input for one parsed request and advances `hist`.
pub fn to_input(req: Request, hist: &mut History) -> PolicyInput {
    if req.reset {
        hist.reset();
    }
    let history = hist.step(&req.obs.state, req.obs.history.as_deref());
    PolicyInput {
        images: req.obs.images,
        state: req.obs.state,
        history,
        prompt: req.obs.prompt,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_fills_then_slides() {
        let mut h = History::new(3);
        assert_eq!(h.step(&[1.0], None), vec![vec![1.0]; 3]);
        assert_eq!(h.step(&[2.0], None), vec![vec![1.0], vec![1.0], vec![2.0]]);
        assert_eq!(h.step(&[3.0], None), vec![vec![1.0], vec![2.0], vec![3.0]]);
        assert_eq!(h.step(&[4.0], None), vec![vec![2.0], vec![3.0], vec![4.0]]);
        h.reset();
        assert_eq!(h.step(&[9.0], None), vec![vec![9.0]; 3]);
        let explicit = vec![vec![5.0], vec![6.0], vec![7.0]];
        assert_eq!(h.step(&[7.0], Some(&explicit)), explicit);
        assert_eq!(h.step(&[8.0], None), vec![vec![6.0], vec![7.0], vec![8.0]]);
    }

    #[test]
    fn resize_identity_and_constant() {
        let img = ImageU8::new(4, 6, (0..72).map(|i| i as u8).collect()).unwrap();
        assert_eq!(resize(&img, 4, 6).unwrap(), img);
        let flat = ImageU8::new(5, 7, vec![77; 105]).unwrap();
        let r = resize(&flat, 3, 2).unwrap();
        assert_eq!((r.height, r.width), (3, 2));
        assert!(r.data.iter().all(|&v| v == 77));
        // A 2x downscale averages each pair of pixels.
        let img = ImageU8::new(1, 2, vec![0, 0, 0, 200, 200, 200]).unwrap();
        let r = resize(&img, 1, 1).unwrap();
        assert_eq!(r.data, vec![100, 100, 100]);
    }

    /// An off-size camera frame parsed by the server has exactly the pixels the training
    /// pipeline's resize gives the same frame (`ImageF32::from_rgb`, what samples are made of).
    #[test]
    fn server_resize_is_the_training_resize() {
        let (h, w, size) = (37usize, 53usize, 16usize);
        let data: Vec<u8> = (0..h * w * 3).map(|i| ((i * 7919) % 251) as u8).collect();
        let meta = ServerMetadata {
            action_horizon: 2,
            action_dim: 1,
            k: 1,
            state_dim: 1,
            history: 1,
            image_size: size,
            cameras: vec!["image".into()],
            model: "test".into(),
        };
        let array = crate::wire::NdArray::new("|u1", vec![h, w, 3], data.clone()).unwrap();
        let map = vec![
            ("observation/image".to_string(), Field::Array(array)),
            (
                "observation/state".to_string(),
                Field::List(vec![Field::Num(0.5)]),
            ),
            ("prompt".to_string(), Field::Str("go".into())),
        ];
        let lim = ParseLimits {
            max_image_side: 1024,
        };
        let served = parse_request(&map, &meta, lim)
            .unwrap()
            .obs
            .images
            .remove(0);
        let rgb = image::RgbImage::from_raw(w as u32, h as u32, data).unwrap();
        let trained = pearl_data::augment::ImageF32::from_rgb(&rgb, size);
        let served_f32: Vec<f32> = {
            let rgb = image::RgbImage::from_raw(size as u32, size as u32, served.data).unwrap();
            pearl_data::augment::ImageF32::from_rgb(&rgb, size).data
        };
        assert_eq!(served_f32, trained.data);
    }

    #[test]
    fn camera_key_aliases() {
        let k0 = camera_keys(0, "image");
        assert_eq!(k0[0], "observation/image");
        assert!(k0.contains(&"full_image".to_string()));
        let k1 = camera_keys(1, "wrist_image");
        assert!(k1.contains(&"observation.images.wrist_image".to_string()));
        assert!(!k1.contains(&"full_image".to_string()));
    }
}
