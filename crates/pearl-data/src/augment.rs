//! Seeded image augmentation on f32 CHW images in [0, 1].
//!
//! * Training (OpenVLA-OFT's RLDS augmentation, in its order): random crop of 90 % of the area
//!   (aspect 1, uniform position) resized back, brightness `+U(-0.2, 0.2)`, contrast
//!   `U(0.8, 1.2)` about the per-channel mean, saturation `U(0.8, 1.2)` (HSV), hue
//!   `+U(-0.05, 0.05)` (fraction of the hue circle); values clipped to [0, 1] after each op.
//! * Teacher (world-model) preprocessing: stretch one side (chosen at random) by `U(0, 7 %)`
//!   and centre-crop back to the original size; one draw shared by every frame of a sample.
//! * Evaluation: centre crop of 90 % of the area resized back (OFT's `center_crop`).
//!
//! Every resize of a camera frame to the policy's `image_size` goes through [`resize_rgb`]:
//! training samples ([`ImageF32::from_rgb`]), the server (`pearl_serve::obs`) and the policy
//! runtime (`pearl_runtime`), so training and serving see the same pixels.

use image::imageops::FilterType;
use image::RgbImage;
use pearl_nn::rng::Rng;

/// An f32 image, channel-first, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct ImageF32 {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl ImageF32 {
    /// From an RGB image, resized to `size x size` with [`resize_rgb`] unless it already has
    /// that size.
    pub fn from_rgb(img: &RgbImage, size: usize) -> Self {
        let resized;
        let img = if img.dimensions() == (size as u32, size as u32) {
            img
        } else {
            resized = resize_rgb(img, size as u32, size as u32);
            &resized
        };
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mut data = vec![0f32; 3 * h * w];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                data[c * h * w + i] = p[c] as f32 / 255.0;
            }
        }
        Self { c: 3, h, w, data }
    }

    /// Back to 8-bit RGB (rounded).
    pub fn to_rgb(&self) -> RgbImage {
        let mut img = RgbImage::new(self.w as u32, self.h as u32);
        let hw = self.h * self.w;
        for (i, p) in img.pixels_mut().enumerate() {
            for c in 0..3.min(self.c) {
                p[c] = (self.data[c * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        img
    }

    fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.data[(c * self.h + y) * self.w + x]
    }
}

/// Area of the evaluation centre crop ([`center_crop`]; OpenVLA-OFT's 0.9).
pub const EVAL_CROP_AREA: f32 = 0.9;

/// The pipeline's one image resize, to `width x height`: the `image` crate's `Triangle` filter
/// (bilinear; on a downscale the kernel widens with the scale, so it averages like an area
/// filter instead of aliasing). A copy when the size already matches.
pub fn resize_rgb(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if img.dimensions() == (width, height) {
        return img.clone();
    }
    image::imageops::resize(img, width, height, FilterType::Triangle)
}

/// Bilinear resample of the box `(x0, y0, bw, bh)` (source pixels, may be fractional) to
/// `out_h x out_w` (pixel centres at +0.5, edges clamped).
pub fn crop_resize(
    img: &ImageF32,
    x0: f32,
    y0: f32,
    bw: f32,
    bh: f32,
    out_h: usize,
    out_w: usize,
) -> ImageF32 {
    let mut data = vec![0f32; img.c * out_h * out_w];
    let sy = bh / out_h as f32;
    let sx = bw / out_w as f32;
    let maxy = img.h as f32 - 1.0;
    let maxx = img.w as f32 - 1.0;
    for oy in 0..out_h {
        let fy = (y0 + (oy as f32 + 0.5) * sy - 0.5).clamp(0.0, maxy);
        let y_a = fy.floor() as usize;
        let y_b = (y_a + 1).min(img.h - 1);
        let ty = fy - y_a as f32;
        for ox in 0..out_w {
            let fx = (x0 + (ox as f32 + 0.5) * sx - 0.5).clamp(0.0, maxx);
            let x_a = fx.floor() as usize;
            let x_b = (x_a + 1).min(img.w - 1);
            let tx = fx - x_a as f32;
            for c in 0..img.c {
                let top = img.at(c, y_a, x_a) * (1.0 - tx) + img.at(c, y_a, x_b) * tx;
                let bot = img.at(c, y_b, x_a) * (1.0 - tx) + img.at(c, y_b, x_b) * tx;
                data[(c * out_h + oy) * out_w + ox] = top * (1.0 - ty) + bot * ty;
            }
        }
    }
    ImageF32 {
        c: img.c,
        h: out_h,
        w: out_w,
        data,
    }
}

/// OFT's augmentation parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct AugmentConfig {
    /// Area fraction of the random crop (OFT: 0.9).
    pub crop_area: f32,
    pub brightness: f32,
    pub contrast: (f32, f32),
    pub saturation: (f32, f32),
    pub hue: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            crop_area: 0.9,
            brightness: 0.2,
            contrast: (0.8, 1.2),
            saturation: (0.8, 1.2),
            hue: 0.05,
        }
    }
}

fn clip(img: &mut ImageF32) {
    img.data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
}

fn uniform(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.uniform_f32()
}

/// Random crop of `area` of the image (aspect 1) at a uniform position, resized back.
pub fn random_crop(img: &ImageF32, area: f32, rng: &mut Rng) -> ImageF32 {
    let s = area.clamp(0.0, 1.0).sqrt();
    let (bw, bh) = (img.w as f32 * s, img.h as f32 * s);
    let x0 = uniform(rng, 0.0, img.w as f32 - bw);
    let y0 = uniform(rng, 0.0, img.h as f32 - bh);
    crop_resize(img, x0, y0, bw, bh, img.h, img.w)
}

/// The central `bw x bh` box of `img` resized back to the image's size.
fn centred_box(img: &ImageF32, bw: f32, bh: f32) -> ImageF32 {
    let (x0, y0) = ((img.w as f32 - bw) / 2.0, (img.h as f32 - bh) / 2.0);
    crop_resize(img, x0, y0, bw, bh, img.h, img.w)
}

/// Centre crop of `area` (evaluation; OFT uses [`EVAL_CROP_AREA`]), resized back.
pub fn center_crop(img: &ImageF32, area: f32) -> ImageF32 {
    let s = area.clamp(0.0, 1.0).sqrt();
    let (bw, bh) = (img.w as f32 * s, img.h as f32 * s);
    centred_box(img, bw, bh)
}

pub fn adjust_brightness(img: &mut ImageF32, delta: f32) {
    img.data.iter_mut().for_each(|v| *v += delta);
    clip(img);
}

pub fn adjust_contrast(img: &mut ImageF32, factor: f32) {
    let hw = img.h * img.w;
    for c in 0..img.c {
        let ch = &mut img.data[c * hw..(c + 1) * hw];
        let mean = ch.iter().sum::<f32>() / hw as f32;
        ch.iter_mut().for_each(|v| *v = (*v - mean) * factor + mean);
    }
    clip(img);
}

fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let mx = r.max(g).max(b);
    let mn = r.min(g).min(b);
    let d = mx - mn;
    let h = if d <= 0.0 {
        0.0
    } else if mx == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if mx == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    let s = if mx > 0.0 { d / mx } else { 0.0 };
    (h, s, mx)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h.rem_euclid(1.0) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

fn map_hsv(img: &mut ImageF32, f: impl Fn(f32, f32, f32) -> (f32, f32, f32)) {
    if img.c < 3 {
        return;
    }
    let hw = img.h * img.w;
    for i in 0..hw {
        let (h, s, v) = rgb_to_hsv(img.data[i], img.data[hw + i], img.data[2 * hw + i]);
        let (h, s, v) = f(h, s, v);
        let (r, g, b) = hsv_to_rgb(h, s, v);
        img.data[i] = r;
        img.data[hw + i] = g;
        img.data[2 * hw + i] = b;
    }
    clip(img);
}

pub fn adjust_saturation(img: &mut ImageF32, factor: f32) {
    map_hsv(img, |h, s, v| (h, (s * factor).clamp(0.0, 1.0), v));
}

pub fn adjust_hue(img: &mut ImageF32, delta: f32) {
    map_hsv(img, |h, s, v| ((h + delta).rem_euclid(1.0), s, v));
}

/// OFT's training augmentation (crop, brightness, contrast, saturation, hue).
pub fn augment_train(img: &ImageF32, cfg: &AugmentConfig, rng: &mut Rng) -> ImageF32 {
    let mut out = random_crop(img, cfg.crop_area, rng);
    let b = uniform(rng, -cfg.brightness, cfg.brightness);
    adjust_brightness(&mut out, b);
    let c = uniform(rng, cfg.contrast.0, cfg.contrast.1);
    adjust_contrast(&mut out, c);
    let s = uniform(rng, cfg.saturation.0, cfg.saturation.1);
    adjust_saturation(&mut out, s);
    let h = uniform(rng, -cfg.hue, cfg.hue);
    adjust_hue(&mut out, h);
    out
}

/// One draw of the teacher stretch: which side, and by how much (factor in `[1, 1 + max]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stretch {
    pub horizontal: bool,
    pub factor: f32,
}

impl Stretch {
    pub const NONE: Stretch = Stretch {
        horizontal: true,
        factor: 1.0,
    };

    pub fn sample(rng: &mut Rng, max_stretch: f32) -> Self {
        let horizontal = rng.uniform_f32() < 0.5;
        let factor = 1.0 + max_stretch * rng.uniform_f32();
        Self { horizontal, factor }
    }

    /// Stretch the chosen side by `factor` and centre-crop back: the source box is the central
    /// `1 / factor` of that side.
    pub fn apply(&self, img: &ImageF32) -> ImageF32 {
        if self.factor == 1.0 {
            return img.clone();
        }
        let (mut bw, mut bh) = (img.w as f32, img.h as f32);
        if self.horizontal {
            bw /= self.factor;
        } else {
            bh /= self.factor;
        }
        centred_box(img, bw, bh)
    }
}

/// Teacher stretch bound (7 %).
pub const TEACHER_MAX_STRETCH: f32 = 0.07;

#[cfg(test)]
mod tests {
    use super::*;

    fn test_image(s: usize) -> ImageF32 {
        let mut img = RgbImage::new(s as u32, s as u32);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([
                (x * 7 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x + y) * 3 % 256) as u8,
            ]);
        }
        ImageF32::from_rgb(&img, s)
    }

    #[test]
    fn augmentation_is_deterministic_for_a_seed() {
        let img = test_image(32);
        let cfg = AugmentConfig::default();
        let a = augment_train(&img, &cfg, &mut Rng::new(11));
        let b = augment_train(&img, &cfg, &mut Rng::new(11));
        let c = augment_train(&img, &cfg, &mut Rng::new(12));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, img);
        assert!(a.data.iter().all(|v| (0.0..=1.0).contains(v)));
        let s1 = Stretch::sample(&mut Rng::new(3), TEACHER_MAX_STRETCH);
        let s2 = Stretch::sample(&mut Rng::new(3), TEACHER_MAX_STRETCH);
        assert_eq!(s1, s2);
        assert!((1.0..=1.07).contains(&s1.factor));
        assert_eq!(s1.apply(&img), s2.apply(&img));
    }

    #[test]
    fn identity_crop_and_colour_ops() {
        let img = test_image(16);
        let same = crop_resize(&img, 0.0, 0.0, 16.0, 16.0, 16, 16);
        for (a, b) in same.data.iter().zip(&img.data) {
            assert!((a - b).abs() < 1e-6);
        }
        let mut x = img.clone();
        adjust_hue(&mut x, 0.0);
        adjust_saturation(&mut x, 1.0);
        for (a, b) in x.data.iter().zip(&img.data) {
            assert!((a - b).abs() < 1e-5);
        }
        let mut gray = img.clone();
        adjust_saturation(&mut gray, 0.0);
        let hw = 16 * 16;
        for i in 0..hw {
            assert!((gray.data[i] - gray.data[hw + i]).abs() < 1e-5);
        }
        // A centre crop of the full area is the identity; 90 % zooms in.
        assert_eq!(center_crop(&img, 1.0).data.len(), img.data.len());
        assert_ne!(center_crop(&img, 0.9), img);
        assert_eq!(img.to_rgb().dimensions(), (16, 16));
    }
}
