use ndvg_core::metrics::{psnr, silhouette_iou, ssim};
use ndvg_tests::{noise, rng};

/// SSIM straight from its definition: a direct 11x11 Gaussian-weighted window per pixel.
fn naive_ssim(a: &[f32], b: &[f32], w: usize, h: usize) -> f64 {
    let g: Vec<f64> = (0..11)
        .map(|i| (-0.5 * ((i as f64 - 5.0) / 1.5).powi(2)).exp())
        .collect();
    let gs: f64 = g.iter().sum();
    let (c1, c2) = (1e-4, 9e-4);
    let mut total = 0.0;
    for c in 0..3 {
        let mut sum = 0.0;
        let mut n = 0;
        for y0 in 0..h - 10 {
            for x0 in 0..w - 10 {
                let (mut mx, mut my, mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for dy in 0..11 {
                    for dx in 0..11 {
                        let wt = g[dx] * g[dy] / (gs * gs);
                        let i = 3 * ((y0 + dy) * w + x0 + dx) + c;
                        let (p, q) = (a[i] as f64, b[i] as f64);
                        mx += wt * p;
                        my += wt * q;
                        sxx += wt * p * p;
                        syy += wt * q * q;
                        sxy += wt * p * q;
                    }
                }
                let (vx, vy, cov) = (
                    (sxx - mx * mx).max(0.0),
                    (syy - my * my).max(0.0),
                    sxy - mx * my,
                );
                sum += ((2.0 * mx * my + c1) * (2.0 * cov + c2))
                    / ((mx * mx + my * my + c1) * (vx + vy + c2));
                n += 1;
            }
        }
        total += sum / n as f64;
    }
    total / 3.0
}

#[test]
fn identical_images() {
    let mut r = rng(100);
    let a = noise(&mut r, 20 * 16 * 3, 0.0, 1.0);
    assert!(psnr(&a, &a).is_infinite());
    assert!((ssim(&a, &a, 20, 16) - 1.0).abs() < 1e-12);
}

#[test]
fn psnr_of_a_known_error() {
    let a = vec![0.5f32; 300];
    let b = vec![0.6f32; 300];
    // MSE 0.01 -> 20 dB.
    assert!((psnr(&a, &b) - 20.0).abs() < 1e-4, "{}", psnr(&a, &b));
}

#[test]
fn ssim_matches_the_direct_definition_and_falls_with_noise() {
    let mut r = rng(101);
    let (w, h) = (23, 17);
    let a: Vec<f32> = (0..w * h * 3)
        .map(|i| ((i % 7) as f32 / 7.0 + 0.1 * ((i / 3) % w) as f32 / w as f32).min(1.0))
        .collect();
    let n1 = noise(&mut r, w * h * 3, -0.05, 0.05);
    let n2 = noise(&mut r, w * h * 3, -0.3, 0.3);
    let b1: Vec<f32> = a
        .iter()
        .zip(&n1)
        .map(|(x, e)| (x + e).clamp(0.0, 1.0))
        .collect();
    let b2: Vec<f32> = a
        .iter()
        .zip(&n2)
        .map(|(x, e)| (x + e).clamp(0.0, 1.0))
        .collect();
    let (s1, s2) = (ssim(&a, &b1, w, h), ssim(&a, &b2, w, h));
    assert!(
        (s1 - naive_ssim(&a, &b1, w, h)).abs() < 1e-10,
        "{s1} vs {}",
        naive_ssim(&a, &b1, w, h)
    );
    assert!((s2 - naive_ssim(&a, &b2, w, h)).abs() < 1e-10);
    assert!(1.0 > s1 && s1 > s2 && s2 > 0.0, "{s1} {s2}");
    assert!(
        (ssim(&b1, &a, w, h) - s1).abs() < 1e-12,
        "SSIM is symmetric"
    );
}

#[test]
fn silhouette_iou_counts_pixels_over_one_half() {
    // Opacity covers pixels 0..6, alpha 2..8: 4 in both of 8 in either.
    let opacity: Vec<f32> = (0..10).map(|i| if i < 6 { 0.9 } else { 0.1 }).collect();
    let alpha: Vec<f32> = (0..10)
        .map(|i| if (2..8).contains(&i) { 1.0 } else { 0.0 })
        .collect();
    assert_eq!(silhouette_iou(&opacity, &alpha), 0.5);
    assert_eq!(silhouette_iou(&alpha, &alpha), 1.0);
    // A vanished object: the render is empty where the data is opaque.
    assert_eq!(silhouette_iou(&[0.0; 10], &alpha), 0.0);
    assert_eq!(silhouette_iou(&[0.0; 4], &[0.2; 4]), 1.0, "both empty");
}
