//! Running a long request list in parts: where to split it so that each part's surviving
//! samples fit, and what the parts came to.

/// Splits rays with `counts[i]` samples each into consecutive ranges (offsets into `counts`)
/// of at most `max_samples` samples; `None` where one ray alone has more.
pub fn split_by_samples(counts: &[u32], max_samples: u32) -> Option<Vec<std::ops::Range<usize>>> {
    let mut parts = Vec::new();
    let (mut start, mut total) = (0usize, 0u64);
    for (i, &c) in counts.iter().enumerate() {
        if c > max_samples {
            return None;
        }
        if total + c as u64 > max_samples as u64 {
            parts.push(start..i);
            (start, total) = (i, 0);
        }
        total += c as u64;
    }
    if start < counts.len() {
        parts.push(start..counts.len());
    }
    Some(parts)
}

/// What [`RaySampler::sample_in_parts`] measured over the whole request list.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PartsSummary {
    /// Surviving samples over all rays.
    pub samples: u64,
    /// Candidate samples over all rays.
    pub candidates: u64,
    /// Parts the work was run in (1 where everything fit at once).
    pub parts: u32,
}

impl PartsSummary {
    pub fn kept_fraction(&self) -> f64 {
        self.samples as f64 / (self.candidates as f64).max(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::split_by_samples;

    #[test]
    fn rays_split_at_their_boundaries_into_parts_that_fit() {
        let counts = [3, 0, 4, 2, 5, 1, 0, 0, 6];
        let parts = split_by_samples(&counts, 7).expect("every ray fits");
        assert_eq!(parts, vec![0..3, 3..5, 5..9]);
        for p in &parts {
            assert!(counts[p.clone()].iter().sum::<u32>() <= 7);
        }
        // One part where everything fits; nothing where a single ray is too long.
        assert_eq!(
            split_by_samples(&counts, 100),
            Some(std::iter::once(0..9).collect())
        );
        assert_eq!(split_by_samples(&counts, 5), None);
        assert_eq!(split_by_samples(&[], 5), Some(vec![]));
    }
}
