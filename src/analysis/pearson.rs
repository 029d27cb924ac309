//! Pearson correlation of each frame's feature map with the reference map F(0).

/// c(t) = Pearson(F(0), F(t)) over the vertices (METHOD.md §4). Keeps only the
/// centred, normalised reference, so memory is one map whatever the length of
/// the sequence.
#[derive(Debug, Clone)]
pub struct OnlinePearson {
    centred: Vec<f64>,
}

impl OnlinePearson {
    /// Fixes the reference map F(0). `None` when it has no variance (or is not
    /// finite): no correlation can be defined against it.
    pub fn new(reference: &[f64]) -> Option<Self> {
        let centred = centred_unit(reference)?;
        Some(OnlinePearson { centred })
    }

    /// Number of vertices of the reference.
    pub fn len(&self) -> usize {
        self.centred.len()
    }

    /// Whether the reference is empty (never true for a constructed value).
    pub fn is_empty(&self) -> bool {
        self.centred.is_empty()
    }

    /// c(t) for the map F(t); `None` when the lengths differ or F(t) is
    /// constant or not finite.
    pub fn correlate(&self, values: &[f64]) -> Option<f64> {
        if values.len() != self.centred.len() {
            return None;
        }
        let v = centred_unit(values)?;
        let c: f64 = self.centred.iter().zip(&v).map(|(a, b)| a * b).sum();
        Some(c.clamp(-1.0, 1.0))
    }
}

/// (x - mean) / |x - mean|, or `None` for constant or non-finite input.
fn centred_unit(x: &[f64]) -> Option<Vec<f64>> {
    if x.is_empty() || !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let mut c: Vec<f64> = x.iter().map(|v| v - mean).collect();
    let norm = c.iter().map(|v| v * v).sum::<f64>().sqrt();
    // Relative threshold: a map equal to its mean up to rounding has no shape.
    let scale = x.iter().map(|v| v.abs()).fold(0.0, f64::max);
    if norm <= 1e-12 * scale.max(f64::MIN_POSITIVE) * (x.len() as f64).sqrt() {
        return None;
    }
    c.iter_mut().for_each(|v| *v /= norm);
    Some(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_closed_form_cases() {
        let f0 = [1.0, 2.0, 3.0, 4.0];
        let p = OnlinePearson::new(&f0).unwrap();
        // Affine images with positive / negative slope correlate exactly +1 / -1.
        assert!((p.correlate(&[3.0, 5.0, 7.0, 9.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((p.correlate(&[4.0, 3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        // Hand value: x = 1..4, y = (1, 3, 2, 4): cov 1.0 (x n), var 1.25 each -> 0.8.
        assert!((p.correlate(&[1.0, 3.0, 2.0, 4.0]).unwrap() - 0.8).abs() < 1e-12);
        assert!(p.correlate(&[1.0, 1.0, 1.0, 1.0]).is_none());
        assert!(p.correlate(&[1.0, 2.0]).is_none());
        assert!(p.correlate(&[1.0, f64::NAN, 2.0, 3.0]).is_none());
        assert!(OnlinePearson::new(&[5.0; 4]).is_none());
    }
}
