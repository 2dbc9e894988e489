//! The free coefficients of FQI's Q-function beside theta: the bias b and, optionally, a
//! state-only baseline `psi(s) . w` (issue 22's "state-only baseline in the Q-function").
//!
//! With `Q(s, u) = phi(s, u) . theta + psi(s) . w + b` the greedy servo is unchanged (psi does
//! not depend on u), but theta no longer has to explain how the cost varies across states:
//! the baseline does. The theta/b QP (eq. 6) becomes
//!
//! ```text
//! min_{theta >= 0, w, b}  1/N |Phi theta + Psi w + 1 b - q|^2 + nu |theta|^2 + nu |w|^2
//! ```
//!
//! and w, b are eliminated in closed form: with `A = [1 Psi; 0 sqrt(N nu) I]` ((N + p) x
//! (p + 1)) and `r = Phi theta - q`, the minimum over (b, w) of the data term plus the ridge is
//! `|E r|^2`, `E r = [r; 0] - A (A^T A)^-1 A^T [r; 0]` (the projection of `[r; 0]` off A's
//! columns, an (N + p)-vector). So the theta QP is [`crate::qp::ThetaQp`] on `E Phi`, `E q`,
//! with p + 1 Cholesky solves of a (p + 1) x (p + 1) system per column, once per sample set.

use crate::FqiError;
use vs_protocol::FromInput;

/// Row-major dense Cholesky factor of a symmetric positive definite matrix.
struct Cholesky {
    n: usize,
    l: Vec<f64>,
}

impl Cholesky {
    fn new(a: &[f64], n: usize) -> Result<Self, FqiError> {
        let mut l = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..=i {
                let mut s = a[i * n + j];
                for k in 0..j {
                    s -= l[i * n + k] * l[j * n + k];
                }
                if i == j {
                    if !(s.is_finite() && s > 0.0) {
                        return Err(FqiError::non_finite(
                            "state baseline: normal equations (not positive definite)",
                            i,
                            s,
                        ));
                    }
                    l[i * n + i] = s.sqrt();
                } else {
                    l[i * n + j] = s / l[j * n + j];
                }
            }
        }
        Ok(Self { n, l })
    }

    /// x = A^-1 b in place.
    fn solve(&self, x: &mut [f64]) {
        let (n, l) = (self.n, &self.l);
        for i in 0..n {
            let mut s = x[i];
            for k in 0..i {
                s -= l[i * n + k] * x[k];
            }
            x[i] = s / l[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = x[i];
            for k in i + 1..n {
                s -= l[k * n + i] * x[k];
            }
            x[i] = s / l[i * n + i];
        }
    }
}

/// The elimination of (b, w) for one sample set (see the module docs).
pub struct FreeCoefficients {
    n: usize,
    p: usize,
    /// Psi, row-major N x p.
    psi: Vec<f64>,
    /// sqrt(N nu), the ridge rows' diagonal.
    ridge: f64,
    chol: Cholesky,
}

impl FreeCoefficients {
    /// Bias b only (p = 0) or bias and baseline weights over the columns of `psi` (row-major,
    /// `n` rows), with ridge weight `nu` on w.
    pub fn new(psi: &[f64], n: usize, nu: f64) -> Result<Self, FqiError> {
        if n == 0 {
            return Err(FqiError::empty("state baseline: no samples"));
        }
        if !psi.len().is_multiple_of(n) {
            return Err(FqiError::shape(
                "state baseline: psi length (multiple of the samples)",
                (psi.len() / n + 1) * n,
                psi.len(),
            ));
        }
        crate::check_finite("state baseline: psi", psi)?;
        let p = psi.len() / n;
        let nn = n as f64;
        // A^T A = [N, 1^T Psi; Psi^T 1, Psi^T Psi + N nu I]
        let d = p + 1;
        let mut g = vec![0.0; d * d];
        g[0] = nn;
        if p > 0 {
            for row in psi.chunks_exact(p) {
                for j in 0..p {
                    g[j + 1] += row[j];
                    for k in 0..=j {
                        g[(j + 1) * d + k + 1] += row[j] * row[k];
                    }
                }
            }
        }
        for j in 0..p {
            g[(j + 1) * d] = g[j + 1];
            g[(j + 1) * d + j + 1] += nn * nu;
            for k in 0..j {
                g[(k + 1) * d + j + 1] = g[(j + 1) * d + k + 1];
            }
        }
        Ok(Self {
            n,
            p,
            psi: psi.to_vec(),
            ridge: (nn * nu).sqrt(),
            chol: Cholesky::new(&g, d)?,
        })
    }

    /// Rows of the eliminated problem: N + p.
    pub fn rows(&self) -> usize {
        self.n + self.p
    }

    /// (b, w) minimising `|1 b + Psi w - r|^2 + N nu |w|^2` for an N-vector r.
    pub fn coefficients(&self, r: &[f64]) -> (f64, Vec<f64>) {
        let (n, p) = (self.n, self.p);
        let mut x = vec![0.0; p + 1];
        for (i, &ri) in r.iter().enumerate().take(n) {
            x[0] += ri;
            for j in 0..p {
                x[j + 1] += self.psi[i * p + j] * ri;
            }
        }
        self.chol.solve(&mut x);
        (x[0], x[1..].to_vec())
    }

    /// `E r`: `[r; 0]` minus its fit by (b, w) (an (N + p)-vector whose squared norm is the
    /// minimum over (b, w) of the data term plus the ridge).
    pub fn eliminate(&self, r: &[f64]) -> Vec<f64> {
        let (n, p) = (self.n, self.p);
        let (b, w) = self.coefficients(r);
        let mut out = Vec::with_capacity(n + p);
        for (i, &ri) in r.iter().enumerate().take(n) {
            let fit: f64 = b + (0..p).map(|j| self.psi[i * p + j] * w[j]).sum::<f64>();
            out.push(ri - fit);
        }
        out.extend(w.iter().map(|wj| -self.ridge * wj));
        out
    }

    /// `E Phi` for row-major `phi` (N x `cols`): row-major (N + p) x `cols`.
    pub fn eliminate_columns(&self, phi: &[f64], cols: usize) -> Vec<f64> {
        let rows = self.rows();
        let mut out = vec![0.0; rows * cols];
        let mut col = vec![0.0; self.n];
        for j in 0..cols {
            for (i, c) in col.iter_mut().enumerate() {
                *c = phi[i * cols + j];
            }
            for (i, v) in self.eliminate(&col).into_iter().enumerate() {
                out[i * cols + j] = v;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// |1 b + Psi w - r|^2 + N nu |w|^2.
    fn objective(psi: &[f64], n: usize, nu: f64, r: &[f64], b: f64, w: &[f64]) -> f64 {
        let p = w.len();
        let data: f64 = (0..n)
            .map(|i| (b + (0..p).map(|j| psi[i * p + j] * w[j]).sum::<f64>() - r[i]).powi(2))
            .sum();
        data + n as f64 * nu * w.iter().map(|x| x * x).sum::<f64>()
    }

    #[test]
    fn the_eliminated_residual_is_the_minimum_over_bias_and_baseline() {
        let (n, p, nu) = (40, 3, 0.05);
        let psi = random(n * p, 1);
        let r = random(n, 2);
        let fc = FreeCoefficients::new(&psi, n, nu).unwrap();
        let (b, w) = fc.coefficients(&r);
        let best = objective(&psi, n, nu, &r, b, &w);
        // stationary: every perturbation of (b, w) costs more
        for k in 0..=p {
            for eps in [1e-3, -1e-3] {
                let (mut b2, mut w2) = (b, w.clone());
                if k == 0 {
                    b2 += eps;
                } else {
                    w2[k - 1] += eps;
                }
                assert!(objective(&psi, n, nu, &r, b2, &w2) > best);
            }
        }
        let e = fc.eliminate(&r);
        assert_eq!(e.len(), n + p);
        let sq: f64 = e.iter().map(|x| x * x).sum();
        assert!((sq - best).abs() < 1e-10 * best.max(1.0), "{sq} vs {best}");
        // E is linear: E Phi's columns are E of each column
        let phi = random(n * 2, 3);
        let ephi = fc.eliminate_columns(&phi, 2);
        let col1: Vec<f64> = (0..n).map(|i| phi[i * 2 + 1]).collect();
        let e1 = fc.eliminate(&col1);
        for i in 0..n + p {
            assert!((ephi[i * 2 + 1] - e1[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn without_a_baseline_it_is_centering() {
        let n = 7;
        let r = random(n, 4);
        let fc = FreeCoefficients::new(&[], n, 0.1).unwrap();
        let mean = r.iter().sum::<f64>() / n as f64;
        let (b, w) = fc.coefficients(&r);
        assert!(w.is_empty());
        assert!((b - mean).abs() < 1e-12);
        let e = fc.eliminate(&r);
        for i in 0..n {
            assert!((e[i] - (r[i] - mean)).abs() < 1e-12);
        }
        assert!(FreeCoefficients::new(&[1.0, f64::NAN], 1, 0.1).is_err());
        assert!(FreeCoefficients::new(&[1.0, 2.0, 3.0], 2, 0.1).is_err());
        assert!(FreeCoefficients::new(&[], 0, 0.1).is_err());
    }
}
