//! A small Levenberg–Marquardt solver for nonlinear least squares with analytic Jacobians,
//! a robust loss, and a covariance of the solution. Linear algebra on faer.
//!
//! Parameters live on a manifold: the problem supplies `retract(x, delta)` (for a pose, a
//! rotation update composed on the left), so the solver never sees a parametrisation's
//! singularities.

use crate::GeometryError::Numerical;
use faer::linalg::solvers::DenseSolveCore;
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// A least-squares problem: minimise Σ ρ(‖r_i(x)‖²) over residual blocks r_i.
pub trait Problem {
    /// Parameter vector (the point on the manifold).
    type Params: Clone;

    /// Degrees of freedom of a parameter update.
    fn dof(&self) -> usize;
    fn residual_count(&self) -> usize;
    /// Residuals per robust block (2 for a reprojection error); `residual_count` must divide.
    fn block_size(&self) -> usize {
        1
    }
    /// Fills `residuals`, and the Jacobian with respect to the update (rows: residuals,
    /// columns: dof) when asked; it comes zeroed, so a sparse problem writes only what is not
    /// zero. Returns false where the residual is undefined (a point behind the camera), which
    /// makes the solver reject the step.
    fn evaluate(
        &self,
        x: &Self::Params,
        residuals: &mut [f64],
        jacobian: Option<&mut Mat<f64>>,
    ) -> bool;
    fn retract(&self, x: &Self::Params, delta: &[f64]) -> Self::Params;
}

/// Robust loss on a block's squared norm s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    Squared,
    /// Quadratic up to `delta`, linear beyond.
    Huber {
        delta: f64,
    },
    /// log(1 + s/c²): strong down-weighting of outliers.
    Cauchy {
        c: f64,
    },
}

impl Loss {
    /// ρ(s), with ρ(s) = s for the squared loss.
    pub fn rho(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => s,
            Loss::Huber { delta } => {
                let r = s.sqrt();
                if r <= delta {
                    s
                } else {
                    2.0 * delta * r - delta * delta
                }
            }
            Loss::Cauchy { c } => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// ρ'(s): the iteratively reweighted least-squares weight of a block.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            Loss::Squared => 1.0,
            Loss::Huber { delta } => {
                let r = s.sqrt();
                if r <= delta {
                    1.0
                } else {
                    delta / r
                }
            }
            Loss::Cauchy { c } => 1.0 / (1.0 + s / (c * c)),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    pub max_iterations: usize,
    /// Stop when the largest gradient component is below this.
    pub gradient_tolerance: f64,
    /// Stop when ‖delta‖ < step_tolerance · (‖delta‖ scale + step_tolerance).
    pub step_tolerance: f64,
    /// Stop when the relative cost decrease is below this.
    pub cost_tolerance: f64,
    pub initial_lambda: f64,
    pub loss: Loss,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            gradient_tolerance: 1e-14,
            step_tolerance: 1e-14,
            cost_tolerance: 1e-16,
            initial_lambda: 1e-4,
            loss: Loss::Squared,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    GradientSmall,
    StepSmall,
    CostConverged,
    MaxIterations,
    /// No step from the start reduced the cost (already at a minimum, or bad start).
    NoProgress,
}

#[derive(Debug, Clone)]
pub struct Report {
    pub iterations: usize,
    /// ½ Σ ρ(‖r_i‖²) at the start and at the solution.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// sqrt(Σ‖r_i‖² / number of blocks): the RMS reprojection error for 2-vectors in pixels.
    pub rms_block_norm: f64,
    pub termination: Termination,
    /// (JᵀWJ)⁻¹ at the solution, in update coordinates: the solution's covariance for unit
    /// residual noise; multiply by σ² for residuals with standard deviation σ.
    pub covariance: Option<Mat<f64>>,
}

fn zero(j: &mut Mat<f64>) {
    for col in 0..j.ncols() {
        for row in 0..j.nrows() {
            j[(row, col)] = 0.0;
        }
    }
}

fn cost(loss: &Loss, residuals: &[f64], block: usize) -> f64 {
    0.5 * residuals
        .chunks(block)
        .map(|b| loss.rho(b.iter().map(|v| v * v).sum()))
        .sum::<f64>()
}

/// Minimises the problem from `x0`; a problem it cannot start on is a `Numerical` error.
pub fn solve<P: Problem>(
    problem: &P,
    x0: P::Params,
    options: &Options,
) -> Result<(P::Params, Report), crate::GeometryError> {
    let (m, n, block) = (
        problem.residual_count(),
        problem.dof(),
        problem.block_size(),
    );
    if m < n {
        return Err(Numerical(format!(
            "{m} residuals cannot determine {n} unknowns"
        )));
    }
    if block == 0 || m % block != 0 {
        return Err(Numerical(format!(
            "{m} residuals do not split into blocks of {block}"
        )));
    }
    let mut x = x0;
    let mut r = vec![0.0; m];
    let mut j = Mat::<f64>::zeros(m, n);
    if !problem.evaluate(&x, &mut r, Some(&mut j)) {
        return Err(Numerical(
            "the residual is undefined at the initial guess".into(),
        ));
    }
    let initial_cost = cost(&options.loss, &r, block);
    let mut current_cost = initial_cost;
    let mut lambda = options.initial_lambda;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    let mut trial_r = vec![0.0; m];
    let mut any_accepted = false;

    while iterations < options.max_iterations {
        iterations += 1;
        let (jtj, g) = normal_equations(&options.loss, &j, &r, block);
        let g_max = (0..n).map(|i| g[(i, 0)].abs()).fold(0.0, f64::max);
        if g_max < options.gradient_tolerance {
            termination = Termination::GradientSmall;
            break;
        }
        // Try damped steps until one lowers the cost.
        let mut accepted = false;
        let mut step_small = false;
        for _ in 0..30 {
            let mut a = jtj.clone();
            for i in 0..n {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Ok(llt) = a.llt(Side::Lower) else {
                lambda *= 10.0;
                continue;
            };
            let delta_mat = llt.solve(&g);
            let delta: Vec<f64> = (0..n).map(|i| -delta_mat[(i, 0)]).collect();
            let step_norm = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
            let candidate = problem.retract(&x, &delta);
            if problem.evaluate(&candidate, &mut trial_r, None) {
                let trial_cost = cost(&options.loss, &trial_r, block);
                if trial_cost <= current_cost {
                    let decrease = current_cost - trial_cost;
                    x = candidate;
                    std::mem::swap(&mut r, &mut trial_r);
                    zero(&mut j);
                    problem.evaluate(&x, &mut r, Some(&mut j));
                    let converged_cost =
                        decrease <= options.cost_tolerance * current_cost.max(f64::MIN_POSITIVE);
                    current_cost = trial_cost;
                    lambda = (lambda / 10.0).max(1e-12);
                    accepted = true;
                    any_accepted = true;
                    if step_norm < options.step_tolerance {
                        step_small = true;
                    } else if converged_cost {
                        termination = Termination::CostConverged;
                    }
                    break;
                }
            }
            if step_norm < options.step_tolerance {
                step_small = true;
                break;
            }
            lambda *= 10.0;
        }
        if step_small {
            termination = Termination::StepSmall;
            break;
        }
        if !accepted {
            termination = if any_accepted {
                Termination::CostConverged
            } else {
                Termination::NoProgress
            };
            break;
        }
        if termination == Termination::CostConverged {
            break;
        }
    }

    let (jtj, _) = normal_equations(&options.loss, &j, &r, block);
    let covariance = jtj.llt(Side::Lower).ok().map(|llt| llt.inverse());
    let blocks = (m / block) as f64;
    let sum_sq: f64 = r.iter().map(|v| v * v).sum();
    Ok((
        x,
        Report {
            iterations,
            initial_cost,
            final_cost: current_cost,
            rms_block_norm: (sum_sq / blocks).sqrt(),
            termination,
            covariance,
        },
    ))
}

/// JᵀWJ and JᵀWr with the robust loss's per-block weights (IRLS).
fn normal_equations(loss: &Loss, j: &Mat<f64>, r: &[f64], block: usize) -> (Mat<f64>, Mat<f64>) {
    let (m, n) = (j.nrows(), j.ncols());
    let mut jw = j.clone();
    let mut rw = Mat::<f64>::zeros(m, 1);
    for (b, chunk) in r.chunks(block).enumerate() {
        let s: f64 = chunk.iter().map(|v| v * v).sum();
        let w = loss.weight(s).sqrt();
        for k in 0..block {
            let row = b * block + k;
            rw[(row, 0)] = w * r[row];
            for c in 0..n {
                jw[(row, c)] *= w;
            }
        }
    }
    let jtj = jw.transpose() * &jw;
    let g = jw.transpose() * &rw;
    (jtj, g)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fits y = a·exp(b·t) to samples.
    struct ExpFit {
        t: Vec<f64>,
        y: Vec<f64>,
    }

    impl Problem for ExpFit {
        type Params = [f64; 2];
        fn dof(&self) -> usize {
            2
        }
        fn residual_count(&self) -> usize {
            self.t.len()
        }
        fn evaluate(&self, x: &[f64; 2], r: &mut [f64], j: Option<&mut Mat<f64>>) -> bool {
            let mut jac = j;
            for (i, (&t, &y)) in self.t.iter().zip(&self.y).enumerate() {
                let e = (x[1] * t).exp();
                r[i] = x[0] * e - y;
                if let Some(j) = jac.as_deref_mut() {
                    j[(i, 0)] = e;
                    j[(i, 1)] = x[0] * t * e;
                }
            }
            true
        }
        fn retract(&self, x: &[f64; 2], d: &[f64]) -> [f64; 2] {
            [x[0] + d[0], x[1] + d[1]]
        }
    }

    fn data(outlier: bool) -> ExpFit {
        let t: Vec<f64> = (0..30).map(|i| i as f64 * 0.1).collect();
        let mut y: Vec<f64> = t.iter().map(|t| 2.0 * (-1.3 * t).exp()).collect();
        if outlier {
            y[10] += 5.0;
        }
        ExpFit { t, y }
    }

    #[test]
    fn recovers_exact_parameters() {
        let (x, report) = solve(&data(false), [1.0, 0.0], &Options::default()).unwrap();
        assert!(
            (x[0] - 2.0).abs() < 1e-12 && (x[1] + 1.3).abs() < 1e-12,
            "{x:?} {report:?}"
        );
        assert!(report.final_cost < 1e-20 && report.initial_cost > 1.0);
        assert!(report.covariance.is_some());
    }

    #[test]
    fn robust_loss_resists_an_outlier() {
        let plain = solve(&data(true), [1.0, 0.0], &Options::default())
            .unwrap()
            .0;
        let options = Options {
            loss: Loss::Cauchy { c: 0.05 },
            ..Options::default()
        };
        let robust = solve(&data(true), [1.0, 0.0], &options).unwrap().0;
        let err = |x: [f64; 2]| (x[0] - 2.0).abs() + (x[1] + 1.3).abs();
        assert!(
            err(robust) < 0.01 && err(robust) < err(plain) / 10.0,
            "{robust:?} vs {plain:?}"
        );
        let huber = Options {
            loss: Loss::Huber { delta: 0.05 },
            ..Options::default()
        };
        let h = solve(&data(true), [1.0, 0.0], &huber).unwrap().0;
        assert!(err(h) < err(plain), "{h:?} vs {plain:?}");
    }

    #[test]
    fn too_few_residuals_is_an_error() {
        let p = ExpFit {
            t: vec![0.0],
            y: vec![1.0],
        };
        assert!(solve(&p, [1.0, 0.0], &Options::default()).is_err());
    }

    #[test]
    fn losses_are_consistent() {
        for loss in [
            Loss::Squared,
            Loss::Huber { delta: 1.0 },
            Loss::Cauchy { c: 1.0 },
        ] {
            for s in [0.01, 0.5, 4.0, 100.0] {
                let h = 1e-6 * s;
                let numeric = (loss.rho(s + h) - loss.rho(s - h)) / (2.0 * h);
                assert!((numeric - loss.weight(s)).abs() < 1e-6, "{loss:?} at {s}");
            }
        }
    }
}
