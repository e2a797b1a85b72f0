//! Vector math: branch-free, auto-vectorizable `exp`, `expm1`, `log1p` and the activations
//! built on them, and the elementwise slice kernels of the MLP ([`slices`]).
//!
//! libm calls do not vectorize, and after faer's AVX-512 kernels (which leave the upper
//! register halves dirty) each legacy-SSE libm call pays an SSE/AVX transition penalty of
//! ~200 ns. These kernels are written as straight-line code with selects only, so LLVM
//! vectorizes the loops that call them. Accuracy: a few ulp (tested against libm).
//!
//! Every function is `#[inline(always)]` so that it is compiled with the target features of
//! the (multiversioned) loop that calls it. `F` selects fused multiply-adds (instantiate it
//! with `true` only where FMA is available; otherwise `mul_add` is a slow libm call).

pub(crate) mod slices;

const LOG2E: f64 = std::f64::consts::LOG2_E;
// fdlibm's split of ln 2: `LN2_HI` has 32 significant bits, so `k * LN2_HI` is exact.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
// Adding 1.5·2^52 rounds to an integer (ties to even) and leaves it in the low mantissa bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
const ROUND_MAGIC_BITS: u64 = 0x4338_0000_0000_0000;
// exp is clamped here so that 2^k stays a normal number (k in [-1022, 1022]).
const EXP_CLAMP: f64 = 708.0;

/// Taylor coefficients 1/k!, k = 2..=13 (the series of (e^r - 1)/r - 1 over r).
const INV_FACT: [f64; 12] = [
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];

/// `a * b + c`, fused when `F`.
#[inline(always)]
pub fn fmadd<const F: bool>(a: f64, b: f64, c: f64) -> f64 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Returns (2^k, r) with x = k ln2 + r, |r| <= ln2/2 (Cody–Waite), x clamped to ±708.
#[inline(always)]
fn reduce<const F: bool>(x: f64) -> (f64, f64) {
    let x = x.clamp(-EXP_CLAMP, EXP_CLAMP);
    let t = fmadd::<F>(x, LOG2E, ROUND_MAGIC);
    let k = t - ROUND_MAGIC;
    let r = fmadd::<F>(-k, LN2_LO, fmadd::<F>(-k, LN2_HI, x));
    // t's low bits hold k + 2^51; move k + 1023 into the exponent field.
    let bits = t
        .to_bits()
        .wrapping_sub(ROUND_MAGIC_BITS)
        .wrapping_add(1023)
        << 52;
    (f64::from_bits(bits), r)
}

/// `Σ_{k=2..13} r^{k-2}/k!` by Horner: e^r = 1 + r + r² · this; truncation < 1e-17
/// relative on |r| <= 0.347.
#[inline(always)]
fn taylor_tail<const F: bool>(r: f64) -> f64 {
    let mut p = INV_FACT[11];
    let mut i = 11;
    while i > 0 {
        i -= 1;
        p = fmadd::<F>(p, r, INV_FACT[i]);
    }
    p
}

/// Returns (2^k, e^r - 1) with x = k ln2 + r, |r| <= ln2/2, x clamped to ±708.
#[inline(always)]
fn exp_reduce<const F: bool>(x: f64) -> (f64, f64) {
    let (s, r) = reduce::<F>(x);
    let em1 = fmadd::<F>(r * r, taylor_tail::<F>(r), r);
    (s, em1)
}

/// e^x for x <= 0 (the MMD's Gaussian kernels), without FMA: the same reduction and series
/// as [`exp`], but e^r is summed by Horner down to the constant term, `((p r + 1) r + 1)`.
/// The MMD kernels use this form; [`exp`] rounds differently in the last bit, so switching
/// would move the MMD's values at the 1e-16 level.
#[inline(always)]
pub fn exp_neg(x: f64) -> f64 {
    let (s, r) = reduce::<false>(x);
    let p = taylor_tail::<false>(r);
    ((p * r + 1.0) * r + 1.0) * s
}

/// e^x for x in [-708, 708]; outside, the value at the clamp (only used where it saturates).
#[inline(always)]
pub fn exp<const F: bool>(x: f64) -> f64 {
    let (s, em1) = exp_reduce::<F>(x);
    fmadd::<F>(s, em1, s)
}

/// e^x - 1 with full relative accuracy near 0; x clamped to ±708.
#[inline(always)]
pub fn expm1<const F: bool>(x: f64) -> f64 {
    let (s, em1) = exp_reduce::<F>(x);
    fmadd::<F>(s, em1, s - 1.0)
}

/// ln(1 + w) for w in [0, 1] (the range softplus needs).
#[inline(always)]
pub fn log1p_unit<const F: bool>(w: f64) -> f64 {
    let u = 1.0 + w;
    log1p_core::<F>(w, u, 1.0 / u)
}

/// ln(1 + w) given u = fl(1 + w) and 1/u.
#[inline(always)]
fn log1p_core<const F: bool>(w: f64, u: f64, inv_u: f64) -> f64 {
    // The rounding error of 1 + w, as a first-order correction (fdlibm's trick).
    let c = (w - (u - 1.0)) * inv_u;
    let big = u > std::f64::consts::SQRT_2;
    let m = if big { 0.5 * u } else { u };
    let k = if big { 1.0 } else { 0.0 };
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    // 2 atanh(s) = 2s (1 + s^2/3 + s^4/5 + ...), |s| <= 0.1716: 12 terms reach 1e-18.
    let mut q = 1.0 / 23.0;
    let mut j = 11;
    while j > 0 {
        j -= 1;
        q = fmadd::<F>(q, s2, 1.0 / (2 * j + 1) as f64);
    }
    let log1pf = 2.0 * s * q;
    fmadd::<F>(k, LN2_HI, log1pf + fmadd::<F>(k, LN2_LO, c))
}

/// tanh(z), a few ulp everywhere (via expm1, so no cancellation near 0).
#[inline(always)]
pub fn tanh<const F: bool>(z: f64) -> f64 {
    let u = expm1::<F>(-2.0 * z.abs());
    let t = -u / (2.0 + u);
    t.copysign(z)
}

/// Logistic sigmoid s = 1/(1+e^{-z}) and its complement 1 - s = e^{-z} s, both accurate.
#[inline(always)]
pub fn sigmoid_pair<const F: bool>(z: f64) -> (f64, f64) {
    let e = exp::<F>(-z);
    let s = 1.0 / (1.0 + e);
    (s, e * s)
}

/// softplus(z) = ln(1 + e^z), computed as max(z, 0) + ln(1 + e^{-|z|}).
#[inline(always)]
pub fn softplus<const F: bool>(z: f64) -> f64 {
    z.max(0.0) + log1p_unit::<F>(exp::<F>(-z.abs()))
}

/// softplus(z) with the sigmoid s(z) and 1 - s(z), sharing one exp and one division:
/// with w = e^{-|z|}, 1/(1+w) is s(|z|) and also the rounding correction of ln(1+w).
#[inline(always)]
pub fn softplus_sigmoid<const F: bool>(z: f64) -> (f64, f64, f64) {
    let w = exp::<F>(-z.abs());
    let u = 1.0 + w;
    let inv = 1.0 / u;
    let (s, c) = if z > 0.0 {
        (inv, w * inv)
    } else {
        (w * inv, inv)
    };
    (z.max(0.0) + log1p_core::<F>(w, u, inv), s, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        if a == b {
            0.0
        } else {
            (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
        }
    }

    fn grid() -> Vec<f64> {
        let mut v = Vec::new();
        // Dense near 0, logarithmic outwards, both signs.
        for i in -4000..=4000 {
            v.push(i as f64 * 1e-3);
        }
        for e in -300..=28 {
            for m in [1.0, 1.234_567, 3.3, 7.77] {
                let x = m * 10f64.powf(e as f64 * 0.1);
                v.push(x);
                v.push(-x);
            }
        }
        v
    }

    #[test]
    fn exp_expm1_match_libm() {
        exp_expm1::<false>();
        exp_expm1::<true>();
    }

    fn exp_expm1<const F: bool>() {
        let mut worst = (0.0f64, 0.0f64);
        for &x in grid().iter().filter(|x| x.abs() <= 700.0) {
            worst.0 = worst.0.max(rel(exp::<F>(x), x.exp()));
            worst.1 = worst.1.max(rel(expm1::<F>(x), x.exp_m1()));
        }
        assert!(worst.0 < 1e-15, "exp worst rel err {}", worst.0);
        assert!(worst.1 < 1e-15, "expm1 worst rel err {}", worst.1);
    }

    #[test]
    fn log1p_tanh_sigmoid_softplus_match_libm() {
        others::<false>();
        others::<true>();
    }

    fn others<const F: bool>() {
        let mut w = 0.0f64;
        for i in 0..=20000 {
            let x = i as f64 / 20000.0;
            w = w.max(rel(log1p_unit::<F>(x), x.ln_1p()));
            let tiny = 10f64.powf(-(i as f64) / 20000.0 * 300.0);
            w = w.max(rel(log1p_unit::<F>(tiny), tiny.ln_1p()));
        }
        assert!(w < 1e-15, "log1p worst rel err {w}");
        let (mut wt, mut ws, mut wc, mut wp) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for &z in grid().iter().filter(|z| z.abs() <= 700.0) {
            wt = wt.max(rel(tanh::<F>(z), z.tanh()));
            let (s, c) = sigmoid_pair::<F>(z);
            ws = ws.max(rel(s, 1.0 / (1.0 + (-z).exp())));
            wc = wc.max(rel(c, 1.0 / (1.0 + z.exp())));
            let sp = if z > 0.0 {
                z + (-z).exp().ln_1p()
            } else {
                z.exp().ln_1p()
            };
            wp = wp.max(rel(softplus::<F>(z), sp));
            let (v, s2, c2) = softplus_sigmoid::<F>(z);
            wp = wp.max(rel(v, sp));
            ws = ws.max(rel(s2, 1.0 / (1.0 + (-z).exp())));
            wc = wc.max(rel(c2, 1.0 / (1.0 + z.exp())));
        }
        assert!(wt < 1e-15, "tanh worst rel err {wt}");
        assert!(ws < 1e-15, "sigmoid worst rel err {ws}");
        assert!(wc < 1e-15, "1-sigmoid worst rel err {wc}");
        assert!(wp < 1e-15, "softplus worst rel err {wp}");
    }

    #[test]
    fn exp_neg_matches_libm() {
        let mut worst = 0.0f64;
        for i in 0..20000 {
            let x = -(i as f64) * 0.035;
            let e = x.exp();
            let rel = ((exp_neg(x) - e) / e).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 4e-16, "worst relative error {worst}");
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn saturation_is_finite() {
        saturation::<false>();
        saturation::<true>();
    }

    fn saturation<const F: bool>() {
        for z in [-1e300, -800.0, -710.0, 710.0, 800.0, 1e300] {
            assert!(tanh::<F>(z).abs() == 1.0);
            let (s, c) = sigmoid_pair::<F>(z);
            assert!(s.is_finite() && c.is_finite() && (s + c - 1.0).abs() < 1e-15);
            assert!(softplus::<F>(z).is_finite());
        }
        assert_eq!(softplus::<F>(1e300), 1e300);
    }
}
