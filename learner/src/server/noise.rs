//! The gradient noise scale of the pushes that updates average (McCandlish et al. 2018, "An Empirical Model of
//! Large-Batch Training"): B_noise = tr Σ / |G|², in gradients, where G is the expected gradient and Σ the
//! covariance of single pushes' gradients around it. It says how much an update gains from averaging more pushes:
//! at the best rate for each batch size, one update of B pushes makes (1 + B_noise) / (B + B_noise) of the
//! progress of B updates of one push each, so batches much larger than B_noise cost experience, and batches up to
//! B_noise are nearly free. An operator reads it beside the batch size (ARCHITECTURE.md, "How gradients become
//! updates").
//!
//! Estimated from what the apply thread has anyway: for an update of n ≥ 2 pushes, the pushes' mean squared norm S
//! (as they went into the mean: clipped and weighted) and the squared norm M of their mean give the unbiased
//! |G|² ≈ (n·M − S)/(n − 1) and tr Σ ≈ n·(S − M)/(n − 1). Updates of one push are paired, two consecutive ones
//! taken as one batch of two. Both estimates are averaged over about [`HORIZON`] gradients before their ratio is
//! taken, since a single batch's |G|² estimate is noisy and may be negative.

/// Gradients over which the two estimates are averaged (an exponential mean, each update weighted by its pushes).
pub const HORIZON: f64 = 256.0;

/// The running estimate.
#[derive(Debug, Default)]
pub struct NoiseScale {
    trace: f64,
    signal: f64,
    observed: bool,
    /// The last single-push update's squared norm while it waits for the next one to make a pair; its gradient
    /// is in `previous` (a buffer kept from pair to pair).
    unpaired: Option<f64>,
    previous: Vec<f32>,
}

impl NoiseScale {
    /// Folds in one update: `mean` is its gradient (the mean of its pushes, as applied) and `squared_norms` the
    /// squared norms of those pushes as they went into it.
    pub fn observe(&mut self, mean: &[f32], squared_norms: &[f64]) {
        match squared_norms {
            [] => {}
            [single] => match self.unpaired.take() {
                None => {
                    self.previous.clear();
                    self.previous.extend_from_slice(mean);
                    self.unpaired = Some(*single);
                }
                Some(previous_square) => {
                    // |(a + b)/2|² = (|a|² + |b|² + 2 a·b) / 4.
                    let dot: f64 = self.previous.iter().zip(mean).map(|(&a, &b)| f64::from(a) * f64::from(b)).sum();
                    let m = (previous_square + single + 2.0 * dot) / 4.0;
                    self.fold(2, (previous_square + single) / 2.0, m);
                }
            },
            many => {
                let n = many.len();
                let s = many.iter().sum::<f64>() / n as f64;
                let m = vsn_common::optim::global_norm(mean).powi(2);
                self.fold(n, s, m);
            }
        }
    }

    fn fold(&mut self, n: usize, s: f64, m: f64) {
        let b = n as f64;
        let signal = (b * m - s) / (b - 1.0);
        let trace = b * (s - m) / (b - 1.0);
        let keep = if self.observed { (1.0 - 1.0 / HORIZON).powf(b) } else { 0.0 };
        self.signal = keep * self.signal + (1.0 - keep) * signal;
        self.trace = keep * self.trace + (1.0 - keep) * trace;
        self.observed = true;
    }

    /// B_noise in gradients (pushes); `None` before any estimate, or while the averaged |G|² is not above 0 (the
    /// gradients are all noise as far as the estimate can tell).
    pub fn estimate(&self) -> Option<f64> {
        (self.observed && self.signal > 0.0).then(|| (self.trace / self.signal).max(0.0))
    }
}

/// The share of the progress of `batch` single-push updates that one update of `batch` pushes makes, at the best
/// rate for each, when the noise scale is `noise_scale` (McCandlish et al.'s ΔL(B) ∝ B / (B + B_noise)).
pub fn batch_efficiency(noise_scale: f64, batch: usize) -> f64 {
    let b = batch.max(1) as f64;
    (1.0 + noise_scale) / (b + noise_scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// Gradients G + noise, with the noise's variance per coordinate `sigma2` (so tr Σ = len · sigma2).
    fn draw(rng: &mut rand_pcg::Pcg64, signal: &[f32], sigma2: f64) -> Vec<f32> {
        let sd = sigma2.sqrt() as f32;
        signal.iter().map(|&g| g + sd * (rng.random::<f32>() - 0.5) * 12f32.sqrt()).collect()
    }

    fn squared(g: &[f32]) -> f64 {
        vsn_common::optim::global_norm(g).powi(2)
    }

    fn mean(grads: &[Vec<f32>]) -> Vec<f32> {
        let n = grads.len() as f32;
        (0..grads[0].len()).map(|i| grads.iter().map(|g| g[i]).sum::<f32>() / n).collect()
    }

    #[test]
    fn the_estimate_recovers_the_noise_scale_of_known_gradients_from_batches_and_from_pairs() {
        // |G|² = 1,000 · 0.01 = 10 and tr Σ = 1,000 · 0.05 = 50: B_noise = 5.
        let signal = vec![0.1f32; 1_000];
        for batch in [1usize, 2, 8] {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(batch as u64);
            let mut scale = NoiseScale::default();
            assert_eq!(scale.estimate(), None);
            for _ in 0..4_000 / batch {
                let grads: Vec<_> = (0..batch).map(|_| draw(&mut rng, &signal, 0.05)).collect();
                let squares: Vec<_> = grads.iter().map(|g| squared(g)).collect();
                scale.observe(&mean(&grads), &squares);
            }
            let estimate = scale.estimate().expect("an estimate");
            assert!((estimate - 5.0).abs() < 1.0, "batches of {batch}: {estimate}");
        }
    }

    #[test]
    fn agreeing_gradients_have_no_noise_and_pure_noise_no_estimate() {
        let mut scale = NoiseScale::default();
        let g = vec![0.5f32; 10];
        scale.observe(&g, &[squared(&g); 4]);
        assert_eq!(scale.estimate(), Some(0.0));
        // Two gradients that cancel: the mean is 0, |G|² is estimated below 0.
        let mut noise = NoiseScale::default();
        noise.observe(&[0.0; 10], &[2.5, 2.5]);
        assert_eq!(noise.estimate(), None);
    }

    #[test]
    fn a_batch_as_large_as_the_noise_scale_makes_most_of_its_progress_and_far_larger_ones_little() {
        assert_eq!(batch_efficiency(3.0, 1), 1.0);
        assert!((batch_efficiency(3.0, 16) - 4.0 / 19.0).abs() < 1e-12);
        assert!(batch_efficiency(1_000.0, 16) > 0.98);
        assert!((batch_efficiency(0.0, 16) - 1.0 / 16.0).abs() < 1e-12, "no noise: one update is worth one push");
    }
}
