//! Deterministic 1-D quadrature and interpolation used to tabulate the centring constants.
//!
//! Composite Gauss–Legendre rules (nodes by Newton's method on the Legendre recurrence,
//! accurate to a few ulp) and a clamped cubic spline on a uniform grid.

/// Gauss–Legendre nodes and weights of order `n` on [-1, 1], nodes ascending.
pub(crate) fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut nodes = vec![0.0; n];
    let mut weights = vec![0.0; n];
    let nf = n as f64;
    for i in 0..n.div_ceil(2) {
        // Tricomi's initial guess, then Newton on P_n.
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (nf + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (p, d) = legendre_and_derivative(n, x);
            dp = d;
            let dx = p / d;
            x -= dx;
            if dx.abs() < 1e-16 {
                let (_, d) = legendre_and_derivative(n, x);
                dp = d;
                break;
            }
        }
        let w = 2.0 / ((1.0 - x * x) * dp * dp);
        nodes[i] = -x;
        nodes[n - 1 - i] = x;
        weights[i] = w;
        weights[n - 1 - i] = w;
    }
    (nodes, weights)
}

/// P_n(x) and P_n'(x) by the three-term recurrence.
fn legendre_and_derivative(n: usize, x: f64) -> (f64, f64) {
    let mut p0 = 1.0;
    let mut p1 = x;
    if n == 0 {
        return (1.0, 0.0);
    }
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    let d = n as f64 * (x * p1 - p0) / (x * x - 1.0);
    (p1, d)
}

/// A composite rule: nodes and weights on an interval.
#[derive(Debug, Clone)]
pub(crate) struct Rule {
    pub nodes: Vec<f64>,
    pub weights: Vec<f64>,
}

impl Rule {
    /// Composite Gauss–Legendre of order `order` on [a, b] with `panels` equal panels.
    pub(crate) fn composite(a: f64, b: f64, panels: usize, order: usize) -> Rule {
        let (x, w) = gauss_legendre(order);
        let panels = panels.max(1);
        let hw = 0.5 * (b - a) / panels as f64;
        let mut nodes = Vec::with_capacity(panels * order);
        let mut weights = Vec::with_capacity(panels * order);
        for p in 0..panels {
            let mid = a + (2 * p + 1) as f64 * hw;
            for (xi, wi) in x.iter().zip(&w) {
                nodes.push(mid + hw * xi);
                weights.push(hw * wi);
            }
        }
        Rule { nodes, weights }
    }

    /// Composite rule on [a, b] with panels no wider than `max_width`.
    pub(crate) fn with_width(a: f64, b: f64, max_width: f64, order: usize) -> Rule {
        let panels = ((b - a) / max_width).ceil().max(1.0) as usize;
        Rule::composite(a, b, panels, order)
    }

    /// Σ w_i g(x_i).
    pub(crate) fn integrate(&self, mut g: impl FnMut(f64) -> f64) -> f64 {
        self.nodes
            .iter()
            .zip(&self.weights)
            .map(|(&x, &w)| w * g(x))
            .sum()
    }
}

/// Clamped cubic spline on the uniform grid `x_j = lo + j h`, j = 0..m-1.
///
/// The end slopes come from fourth-order one-sided differences, so the interpolation
/// error is O(h⁴) up to the ends.
#[derive(Debug, Clone)]
pub(crate) struct UniformSpline {
    lo: f64,
    h: f64,
    y: Vec<f64>,
    /// Second derivatives at the knots.
    m: Vec<f64>,
}

impl UniformSpline {
    /// Spline through `y` (at least 5 values) on the grid starting at `lo` with step `h`.
    pub(crate) fn new(lo: f64, h: f64, y: Vec<f64>) -> UniformSpline {
        let n = y.len();
        debug_assert!(n >= 5);
        // Fourth-order one-sided first derivatives at both ends.
        let d0 = (-25.0 * y[0] + 48.0 * y[1] - 36.0 * y[2] + 16.0 * y[3] - 3.0 * y[4]) / (12.0 * h);
        let dn = (25.0 * y[n - 1] - 48.0 * y[n - 2] + 36.0 * y[n - 3] - 16.0 * y[n - 4]
            + 3.0 * y[n - 5])
            / (12.0 * h);
        // Clamped spline system for the second derivatives m (Thomas algorithm):
        // row 0:     2 m0 + m1 = 6/h ((y1-y0)/h - d0)
        // row j:     m_{j-1} + 4 m_j + m_{j+1} = 6/h² (y_{j+1} - 2 y_j + y_{j-1})
        // row n-1:   m_{n-2} + 2 m_{n-1} = 6/h (dn - (y_{n-1}-y_{n-2})/h)
        let mut diag = vec![4.0; n];
        let mut rhs = vec![0.0; n];
        diag[0] = 2.0;
        diag[n - 1] = 2.0;
        rhs[0] = 6.0 / h * ((y[1] - y[0]) / h - d0);
        rhs[n - 1] = 6.0 / h * (dn - (y[n - 1] - y[n - 2]) / h);
        for j in 1..n - 1 {
            rhs[j] = 6.0 / (h * h) * (y[j + 1] - 2.0 * y[j] + y[j - 1]);
        }
        // Off-diagonals are all 1.
        for j in 1..n {
            let f = 1.0 / diag[j - 1];
            diag[j] -= f;
            rhs[j] -= f * rhs[j - 1];
        }
        let mut m = vec![0.0; n];
        m[n - 1] = rhs[n - 1] / diag[n - 1];
        for j in (0..n - 1).rev() {
            m[j] = (rhs[j] - m[j + 1]) / diag[j];
        }
        UniformSpline { lo, h, y, m }
    }

    /// Value at `x`; outside the grid the end cubic is extended.
    pub(crate) fn eval(&self, x: f64) -> f64 {
        let n = self.y.len();
        let t = (x - self.lo) / self.h;
        // `as usize` saturates (NaN -> 0), so the index is always valid.
        let j = (t.floor().max(0.0) as usize).min(n - 2);
        let a = t - j as f64;
        let b = 1.0 - a;
        let h2 = self.h * self.h / 6.0;
        b * self.y[j]
            + a * self.y[j + 1]
            + h2 * ((b * b * b - b) * self.m[j] + (a * a * a - a) * self.m[j + 1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauss_legendre_integrates_polynomials_exactly() {
        for n in [1, 2, 5, 10, 20, 31] {
            let (x, w) = gauss_legendre(n);
            assert!((w.iter().sum::<f64>() - 2.0).abs() < 1e-14);
            for k in 0..(2 * n) {
                let q: f64 = x.iter().zip(&w).map(|(&x, &w)| w * x.powi(k as i32)).sum();
                let exact = if k % 2 == 1 {
                    0.0
                } else {
                    2.0 / (k as f64 + 1.0)
                };
                assert!((q - exact).abs() < 1e-13, "n={n} k={k}: {q} vs {exact}");
            }
            assert!(x.windows(2).all(|p| p[0] < p[1]));
        }
    }

    #[test]
    fn composite_rule_gaussian_moments() {
        let r = Rule::with_width(-12.0, 12.0, 0.5, 20);
        let phi = |w: f64| (-0.5 * w * w).exp() / (2.0 * std::f64::consts::PI).sqrt();
        assert!((r.integrate(phi) - 1.0).abs() < 1e-14);
        assert!((r.integrate(|w| w * w * phi(w)) - 1.0).abs() < 1e-14);
        assert!((r.integrate(|w| w.powi(4) * phi(w)) - 3.0).abs() < 1e-13);
    }

    #[test]
    fn spline_is_fourth_order() {
        let g = |x: f64| (3.0 * x).sin() + x.exp();
        let err = |m: usize| {
            let h = 1.0 / (m - 1) as f64;
            let s = UniformSpline::new(0.0, h, (0..m).map(|j| g(j as f64 * h)).collect());
            (0..10 * m)
                .map(|k| {
                    let x = k as f64 / (10 * m) as f64;
                    (s.eval(x) - g(x)).abs()
                })
                .fold(0.0, f64::max)
        };
        let (e1, e2) = (err(65), err(129));
        assert!(e1 < 1e-7 && e2 < 1e-8, "{e1} {e2}");
        assert!(e1 / e2 > 12.0, "order: {e1} / {e2}");
    }
}
