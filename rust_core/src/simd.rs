//! The instruction-set level of this crate's own run-time dispatched kernels (the MLP chunk
//! kernel, [`crate::mlp`], and the MMD loops of the OCP), with a ceiling read once from the
//! environment variable `GEMSMPC_SIMD`.
//!
//! - unset, empty or `native`: the best build the CPU supports;
//! - `avx2`: at most the AVX2 + FMA build (an AVX-512 CPU computes these kernels as an
//!   AVX2 CPU does);
//! - `portable`: the portable build (no SIMD multiversioning; FMA only if the compile target
//!   has it).
//!
//! Why: the last bits of the MLP's results depend on the build (fused multiply-adds, SIMD
//! width), so the same inputs give results one ulp apart on CPUs of different levels. The
//! ceiling lets a test run exercise another build on one machine. It does not reach faer's
//! matrix products, which choose their own kernels at run time.
//!
//! A value not understood is treated as `native` here (the kernels have no error path); the
//! Python binding refuses it at import with [`requested`]'s message.

use std::sync::OnceLock;

/// The environment variable holding the ceiling.
pub const ENV_VAR: &str = "GEMSMPC_SIMD";

/// A build of the dispatched kernels, ordered from the lowest to the highest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimdLevel {
    /// No multiversioning: the compile target's instruction set.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512 F + DQ (with AVX2 + FMA).
    Avx512,
}

impl SimdLevel {
    /// The name used in `GEMSMPC_SIMD` and in reports: `portable`, `avx2`, `avx512`.
    pub fn name(self) -> &'static str {
        match self {
            SimdLevel::Portable => "portable",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }
}

/// The ceiling `GEMSMPC_SIMD` requests (`Avx512`, i.e. none, if unset, empty or `native`).
///
/// # Errors
/// A message naming the variable, its value and the accepted values if the value is none of
/// `native`, `avx512`, `avx2`, `portable` (case-insensitive) or is not valid Unicode.
pub fn requested() -> Result<SimdLevel, String> {
    parse(std::env::var(ENV_VAR))
}

/// [`requested`] for a given result of `std::env::var`.
fn parse(var: Result<String, std::env::VarError>) -> Result<SimdLevel, String> {
    let expected = "expected one of native, avx512, avx2, portable";
    match var {
        Err(std::env::VarError::NotPresent) => Ok(SimdLevel::Avx512),
        Err(std::env::VarError::NotUnicode(v)) => {
            Err(format!("{ENV_VAR}={v:?} is not valid Unicode; {expected}"))
        }
        Ok(v) => match v.trim().to_ascii_lowercase().as_str() {
            "" | "native" | "avx512" => Ok(SimdLevel::Avx512),
            "avx2" => Ok(SimdLevel::Avx2),
            "portable" => Ok(SimdLevel::Portable),
            _ => Err(format!("{ENV_VAR}={v:?} not understood; {expected}")),
        },
    }
}

/// The best build this CPU supports.
pub fn detected() -> SimdLevel {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            if has!("avx512f") && has!("avx512dq") {
                return SimdLevel::Avx512;
            }
            return SimdLevel::Avx2;
        }
    }
    SimdLevel::Portable
}

/// The build the dispatched kernels use: the detected level, capped by `GEMSMPC_SIMD`
/// (read once per process).
pub fn level() -> SimdLevel {
    static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
    *LEVEL.get_or_init(|| detected().min(requested().unwrap_or(SimdLevel::Avx512)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_is_capped_by_detection() {
        assert!(level() <= detected());
        assert_eq!(SimdLevel::Avx2.name(), "avx2");
        assert!(SimdLevel::Portable < SimdLevel::Avx2 && SimdLevel::Avx2 < SimdLevel::Avx512);
    }

    #[test]
    fn parse_values_and_errors() {
        use std::env::VarError::NotPresent;
        let ok = |v: &str| parse(Ok(v.to_string()));
        assert_eq!(parse(Err(NotPresent)), Ok(SimdLevel::Avx512));
        assert_eq!(ok(""), Ok(SimdLevel::Avx512));
        assert_eq!(ok("native"), Ok(SimdLevel::Avx512));
        assert_eq!(ok(" AVX2 "), Ok(SimdLevel::Avx2));
        assert_eq!(ok("portable"), Ok(SimdLevel::Portable));
        let e = ok("sse").unwrap_err();
        assert!(
            e.contains("GEMSMPC_SIMD=\"sse\" not understood") && e.contains("portable"),
            "{e}"
        );
    }
}
