//! Twin of `shaders/total_variation.wgsl`: L = (1/3) sum_axes mean |second difference|.

pub use crate::shared::stencil_counts;

fn strides(res: [usize; 3]) -> [usize; 3] {
    [res[1] * res[2], res[2], 1]
}

fn coords(i: usize, res: [usize; 3]) -> [usize; 3] {
    [
        (i / (res[1] * res[2])) % res[0],
        (i / res[2]) % res[1],
        i % res[2],
    ]
}

pub fn total_variation(channels: usize, res: [usize; 3], grid: &[f64]) -> f64 {
    let counts = stencil_counts(channels, res);
    let s = strides(res);
    let mut sums = [0.0; 3];
    for i in 0..grid.len() {
        let x = coords(i, res);
        for a in 0..3 {
            if x[a] >= 1 && x[a] + 1 < res[a] {
                sums[a] += (grid[i + s[a]] - 2.0 * grid[i] + grid[i - s[a]]).abs();
            }
        }
    }
    (0..3)
        .filter(|&a| counts[a] > 0)
        .map(|a| sums[a] / counts[a] as f64)
        .sum::<f64>()
        / 3.0
}

/// d L / d grid (sign(0) = 0).
pub fn total_variation_grad(channels: usize, res: [usize; 3], grid: &[f64]) -> Vec<f64> {
    let counts = stencil_counts(channels, res);
    let s = strides(res);
    let mut g = vec![0.0; grid.len()];
    for i in 0..grid.len() {
        let x = coords(i, res);
        for a in 0..3 {
            if x[a] >= 1 && x[a] + 1 < res[a] {
                let d = grid[i + s[a]] - 2.0 * grid[i] + grid[i - s[a]];
                let sg = if d > 0.0 {
                    1.0
                } else if d < 0.0 {
                    -1.0
                } else {
                    0.0
                };
                let c = sg / (3.0 * counts[a] as f64);
                g[i + s[a]] += c;
                g[i] -= 2.0 * c;
                g[i - s[a]] += c;
            }
        }
    }
    g
}
