//! Image quality metrics as the NeRF literature computes them: PSNR over the whole image,
//! and SSIM with an 11-tap Gaussian window (sigma 1.5), k1 = 0.01, k2 = 0.03, data range 1,
//! 'valid' filtering, per channel, averaged over the map and the channels.

/// PSNR in dB of two images of equal length with values in [0, 1] (infinite when equal).
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "psnr: images differ in size");
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    -10.0 * mse.log10()
}

/// Intersection over union of two silhouettes: the pixels where the rendered opacity and
/// the dataset's alpha exceed one half. 1 where both are empty. It sees what PSNR on a
/// white background cannot: a white object that vanished (bouncingballs' plate) leaves the
/// colour right and the silhouette wrong.
pub fn silhouette_iou(opacity: &[f32], alpha: &[f32]) -> f64 {
    assert_eq!(
        opacity.len(),
        alpha.len(),
        "silhouette_iou: images differ in size"
    );
    let (mut both, mut either) = (0usize, 0usize);
    for (&o, &a) in opacity.iter().zip(alpha) {
        let (p, q) = (o > 0.5, a > 0.5);
        both += (p && q) as usize;
        either += (p || q) as usize;
    }
    if either == 0 {
        1.0
    } else {
        both as f64 / either as f64
    }
}

fn gaussian_taps() -> [f64; 11] {
    let mut t = [0.0; 11];
    for (i, v) in t.iter_mut().enumerate() {
        let x = i as f64 - 5.0;
        *v = (-0.5 * x * x / (1.5 * 1.5)).exp();
    }
    let s: f64 = t.iter().sum();
    t.map(|v| v / s)
}

/// Separable 'valid' Gaussian filter of a w x h single-channel image.
fn blur(img: &[f64], w: usize, h: usize) -> (Vec<f64>, usize, usize) {
    let t = gaussian_taps();
    let (w1, h1) = (w - 10, h - 10);
    let mut rows = vec![0.0; w1 * h];
    for y in 0..h {
        for x in 0..w1 {
            rows[y * w1 + x] = (0..11).map(|k| t[k] * img[y * w + x + k]).sum();
        }
    }
    let mut out = vec![0.0; w1 * h1];
    for y in 0..h1 {
        for x in 0..w1 {
            out[y * w1 + x] = (0..11).map(|k| t[k] * rows[(y + k) * w1 + x]).sum();
        }
    }
    (out, w1, h1)
}

/// Mean SSIM of two interleaved RGB images (w x h x 3, values in [0, 1]). Needs w, h >= 11.
pub fn ssim(a: &[f32], b: &[f32], w: usize, h: usize) -> f64 {
    assert_eq!(a.len(), w * h * 3, "ssim: first image is not {w}x{h}x3");
    assert_eq!(b.len(), w * h * 3, "ssim: second image is not {w}x{h}x3");
    assert!(w >= 11 && h >= 11, "ssim needs images of at least 11x11");
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    for c in 0..3 {
        let x: Vec<f64> = (0..w * h).map(|i| a[3 * i + c] as f64).collect();
        let y: Vec<f64> = (0..w * h).map(|i| b[3 * i + c] as f64).collect();
        let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<f64>>();
        let (mx, _, _) = blur(&x, w, h);
        let (my, _, _) = blur(&y, w, h);
        let (sxx, _, _) = blur(&prod(&x, &x), w, h);
        let (syy, _, _) = blur(&prod(&y, &y), w, h);
        let (sxy, _, _) = blur(&prod(&x, &y), w, h);
        let n = mx.len();
        let mut sum = 0.0;
        for i in 0..n {
            let (ux, uy) = (mx[i], my[i]);
            // Clamp the variances at zero as the reference implementation does.
            let vx = (sxx[i] - ux * ux).max(0.0);
            let vy = (syy[i] - uy * uy).max(0.0);
            let cov = sxy[i] - ux * uy;
            sum += ((2.0 * ux * uy + c1) * (2.0 * cov + c2))
                / ((ux * ux + uy * uy + c1) * (vx + vy + c2));
        }
        total += sum / n as f64;
    }
    total / 3.0
}
