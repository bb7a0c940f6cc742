//! Weight averaging (Polyak): an exponential moving average of the net's variables over the
//! optimiser's steps, served instead of the last iterate. An average over the end of a run
//! sits nearer the middle of the flat region the iterates wander in than any one of them, so
//! it depends less on which batch came last (the seed).

use tch::{nn, Kind, Tensor};

/// The average of every floating-point variable of a var store — trainable weights and
/// BatchNorm running statistics alike, so the averaged net's normalisation matches its
/// weights.
pub(super) struct WeightAverage {
    decay: f64,
    updates: u64,
    /// (the live variable, its average), sharing no storage.
    pairs: Vec<(Tensor, Tensor)>,
}

impl WeightAverage {
    pub(super) fn new(vs: &nn::VarStore, decay: f64) -> Self {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        // A fixed order: the var store's map has none.
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let pairs = tch::no_grad(|| {
            variables
                .into_iter()
                .filter(|(_, t)| matches!(t.kind(), Kind::Float | Kind::Double | Kind::Half))
                .map(|(_, live)| {
                    let average = live.detach().copy();
                    (live, average)
                })
                .collect()
        });
        Self {
            decay,
            updates: 0,
            pairs,
        }
    }

    /// Folds the live variables in, after an optimiser step. The decay ramps up as
    /// (1 + n) / (10 + n) over the first updates so the average is not held by the initial
    /// weights.
    pub(super) fn update(&mut self) -> Result<(), tch::TchError> {
        self.updates += 1;
        let n = self.updates as f64;
        let decay = self.decay.min((1.0 + n) / (10.0 + n));
        tch::no_grad(|| {
            for (live, average) in &mut self.pairs {
                let _ = average.f_lerp_(&*live, 1.0 - decay)?;
            }
            Ok(())
        })
    }

    /// Exchanges the live variables and the average: the net then runs with the averaged
    /// weights, and a second call restores the live ones (training goes on from where it was).
    pub(super) fn swap(&mut self) -> Result<(), tch::TchError> {
        tch::no_grad(|| {
            for (live, average) in &mut self.pairs {
                let held = live.f_detach_copy()?;
                live.f_copy_(average)?;
                average.f_copy_(&held)?;
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn the_average_follows_the_steps_and_swaps_back() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut w = vs.root().zeros("w", &[2]);
        let mut average = WeightAverage::new(&vs, 0.5);
        for value in [1.0, 2.0, 3.0] {
            let _ = tch::no_grad(|| w.fill_(value));
            average.update().unwrap();
        }
        // Decays min(0.5, 2/11), min(0.5, 3/12), min(0.5, 4/13): 0 → 0.818 → 1.705 → 2.601.
        average.swap().unwrap();
        let averaged = w.double_value(&[0]);
        assert!((averaged - 2.601).abs() < 1e-3, "{averaged}");
        average.swap().unwrap();
        assert_eq!(w.double_value(&[1]), 3.0);
    }
}
