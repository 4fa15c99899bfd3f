//! Twin of `shaders/scan.wgsl`.

pub fn exclusive_scan(values: &[u32]) -> Vec<u32> {
    let mut acc = 0u32;
    values
        .iter()
        .map(|&v| {
            let before = acc;
            acc = acc.wrapping_add(v);
            before
        })
        .collect()
}

/// Indices of the non-zero flags, in order.
pub fn compact(flags: &[u32]) -> Vec<u32> {
    flags
        .iter()
        .enumerate()
        .filter(|(_, &f)| f != 0)
        .map(|(i, _)| i as u32)
        .collect()
}
