//! IPOPT's callbacks without Python: the NLPs as CasADi external functions.
//!
//! CasADi loads compiled functions through a C API (`casadi::external(name, library)`):
//! for a function `name` it looks up `name` (the evaluation), `name_n_in`, `name_n_out`,
//! `name_sparsity_in`, `name_sparsity_out`, `name_name_in` and `name_name_out`. This module
//! exports four such functions from `gemsmpc._core` itself, one per callback CasADi's IPOPT
//! interface makes:
//!
//! | symbol | inputs | outputs |
//! |---|---|---|
//! | `gemsmpc_nlp_fg` | x (n_vars), p (1) | f, g (n_cons) |
//! | `gemsmpc_nlp_grad_f` | x, p | f, ∇f (n_vars) |
//! | `gemsmpc_nlp_jac_g` | x, p | g, ∂g/∂x (the Jacobian's pattern) |
//! | `gemsmpc_nlp_hess_l` | x, p, lam_f (1), lam_g (n_cons) | upper triangle of σ∇²f + Σλ∇²g |
//!
//! Which NLP: the parameter p is the NLP's handle (`casadi_begin()`; a small integer, exact in
//! a double), looked up in a registry of weak references. The patterns: CasADi reads them
//! once, when `casadi.external` constructs the function, and `casadi_begin()` makes them the
//! pending ones until `casadi_end()` (the C API's sparsity functions take no argument to say
//! whose; the pending handle is per thread). Outputs CasADi does not need come as null pointers.
//!
//! Each handle keeps the last point's values and first derivatives (keyed by the exact x),
//! as the Python callbacks did: IPOPT asks for f, g, ∇f and ∂g/∂x separately at one point,
//! and the counts of `casadi_stats()` are those of the NLP evaluations themselves (one
//! `eval_f_g` per new point, one `eval_grad_jac`, one `eval_hess` per call). Failures (an
//! error of the NLP, non-finite outputs, a panic, an unknown handle) return 1: CasADi reports
//! an evaluation error to IPOPT, which shortens its step; `casadi_stats()["last_error"]` says
//! what happened. No Python object is touched here, so the GIL is neither needed nor taken.

use std::cell::RefCell;
use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock, Weak};
use std::time::Instant;

use gemsmpc_core::ocp::{Nlp, Sparsity};

/// CasADi's integer (`casadi_int`: long long in its Python wheels).
type CInt = i64;

/// A lock that survives a panic of an earlier holder (the data is plain numbers: an
/// interrupted evaluation leaves at worst a stale cache, which every entry point resets).
pub(crate) fn lock<T: ?Sized>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The NLP methods counted and timed, in the order of `casadi_stats()`.
pub(crate) const METHODS: [&str; 3] = ["eval_f_g", "eval_grad_jac", "eval_hess"];

/// CasADi's compressed column pattern `[nrow, ncol, colind (ncol + 1), row (nnz)]`.
fn compressed(nrow: usize, ncol: usize, entries: &[(usize, usize)]) -> Vec<CInt> {
    let mut out = Vec::with_capacity(3 + ncol + entries.len());
    out.push(nrow as CInt);
    out.push(ncol as CInt);
    let mut colind = vec![0usize; ncol + 1];
    for &(_, c) in entries {
        colind[c + 1] += 1;
    }
    for c in 0..ncol {
        colind[c + 1] += colind[c];
    }
    out.extend(colind.iter().map(|&k| k as CInt));
    out.extend(entries.iter().map(|&(r, _)| r as CInt));
    out
}

fn dense(n: usize) -> Vec<CInt> {
    let all: Vec<(usize, usize)> = (0..n).map(|r| (r, 0)).collect();
    compressed(n, 1, &all)
}

/// The pattern of `entries` (row, col) in CasADi's order (by column, then row) and the
/// permutation `perm` with casadi_values[k] = values[perm[k]]; an error on a duplicate.
fn casadi_order(
    nrow: usize,
    ncol: usize,
    entries: Vec<(usize, usize)>,
    what: &str,
) -> Result<(Vec<CInt>, Vec<usize>), String> {
    let mut perm: Vec<usize> = (0..entries.len()).collect();
    perm.sort_by_key(|&k| (entries[k].1, entries[k].0));
    let sorted: Vec<(usize, usize)> = perm.iter().map(|&k| entries[k]).collect();
    if sorted.windows(2).any(|w| w[0] == w[1]) {
        return Err(format!("{what}: duplicate entries in the sparsity pattern"));
    }
    if sorted.iter().any(|&(r, c)| r >= nrow || c >= ncol) {
        return Err(format!(
            "{what}: index out of range for shape ({nrow}, {ncol})"
        ));
    }
    Ok((compressed(nrow, ncol, &sorted), perm))
}

/// The patterns CasADi reads at construction.
struct Patterns {
    x: Vec<CInt>,
    g: Vec<CInt>,
    scalar: Vec<CInt>,
    jac: Vec<CInt>,
    hess: Vec<CInt>,
}

/// What a handle remembers between calls (reset by `casadi_reset`).
struct State {
    /// The point of `f`, `g` (valid when `fg_valid`; the buffer is reused).
    fg_key: Vec<f64>,
    fg_valid: bool,
    f: f64,
    g: Vec<f64>,
    fg_finite: (bool, bool),
    /// The point of `grad`, `jac` (valid when `d_valid`).
    d_key: Vec<f64>,
    d_valid: bool,
    grad: Vec<f64>,
    /// ∂g/∂x values in CasADi's order.
    jac: Vec<f64>,
    d_finite: (bool, bool),
    /// Scratch of the NLP's own order (Jacobian and Hessian values).
    jac_raw: Vec<f64>,
    hess_raw: Vec<f64>,
    calls: [u64; 3],
    ns: [u64; 3],
    last_error: Option<String>,
}

/// One NLP as CasADi sees it.
pub(crate) struct Native {
    id: u64,
    nlp: Arc<Mutex<dyn Nlp>>,
    n_vars: usize,
    n_cons: usize,
    patterns: Patterns,
    jac_perm: Vec<usize>,
    hess_perm: Vec<usize>,
    state: Mutex<State>,
}

fn registry() -> &'static Mutex<HashMap<u64, Weak<Native>>> {
    static REGISTRY: OnceLock<Mutex<HashMap<u64, Weak<Native>>>> = OnceLock::new();
    REGISTRY.get_or_init(|| Mutex::new(HashMap::new()))
}

thread_local! {
    /// The handle whose patterns `casadi.external` reads now, per thread: CasADi constructs
    /// a function (and reads its patterns) in the thread that asks for it, so two threads
    /// building solvers at once each read their own NLP's (a process-wide slot let one
    /// thread's functions get the other's patterns).
    static PENDING: RefCell<Option<Arc<Native>>> = const { RefCell::new(None) };
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

impl Native {
    /// Registers `nlp` under a new handle.
    pub(crate) fn register(nlp: Arc<Mutex<dyn Nlp>>) -> Result<Arc<Native>, String> {
        let (n_vars, n_cons, jac, hess) = {
            let g = lock(&nlp);
            let (nv, nc) = (g.n_vars(), g.n_cons());
            let jac = triplets(g.jac_sparsity());
            // CasADi's IPOPT interface takes the upper triangle: the transpose of ours.
            let hess: Vec<(usize, usize)> = triplets(g.hess_sparsity())
                .into_iter()
                .map(|(r, c)| (c, r))
                .collect();
            if hess.iter().any(|&(r, c)| r > c) {
                return Err("hess_sparsity: expected the lower triangle (row >= col)".into());
            }
            (nv, nc, jac, hess)
        };
        let (jac_sp, jac_perm) = casadi_order(n_cons, n_vars, jac, "jac_sparsity")?;
        let (hess_sp, hess_perm) = casadi_order(n_vars, n_vars, hess, "hess_sparsity")?;
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        let native = Arc::new(Native {
            id,
            nlp,
            n_vars,
            n_cons,
            patterns: Patterns {
                x: dense(n_vars),
                g: dense(n_cons),
                scalar: dense(1),
                jac: jac_sp,
                hess: hess_sp,
            },
            jac_perm: jac_perm.clone(),
            hess_perm: hess_perm.clone(),
            state: Mutex::new(State {
                fg_key: Vec::with_capacity(n_vars),
                fg_valid: false,
                f: 0.0,
                g: vec![0.0; n_cons],
                fg_finite: (false, false),
                d_key: Vec::with_capacity(n_vars),
                d_valid: false,
                grad: vec![0.0; n_vars],
                jac: vec![0.0; jac_perm.len()],
                d_finite: (false, false),
                jac_raw: vec![0.0; jac_perm.len()],
                hess_raw: vec![0.0; hess_perm.len()],
                calls: [0; 3],
                ns: [0; 3],
                last_error: None,
            }),
        });
        lock(registry()).insert(id, Arc::downgrade(&native));
        Ok(native)
    }

    /// The handle (CasADi's parameter p).
    pub(crate) fn id(&self) -> u64 {
        self.id
    }

    /// Makes this handle's patterns the ones `casadi.external` reads in this thread
    /// (`None`: none).
    pub(crate) fn set_pending(native: Option<Arc<Native>>) {
        PENDING.with(|p| *p.borrow_mut() = native);
    }

    /// Forgets the cached point (the NLP's parameters changed).
    pub(crate) fn invalidate(&self) {
        let mut s = lock(&self.state);
        s.fg_valid = false;
        s.d_valid = false;
    }

    /// Zeroes the counters, forgets the last error and the cached point.
    pub(crate) fn reset(&self) {
        let mut s = lock(&self.state);
        s.fg_valid = false;
        s.d_valid = false;
        s.calls = [0; 3];
        s.ns = [0; 3];
        s.last_error = None;
    }

    /// (calls, ns per method in `METHODS` order, last error).
    pub(crate) fn stats(&self) -> ([u64; 3], [u64; 3], Option<String>) {
        let s = lock(&self.state);
        (s.calls, s.ns, s.last_error.clone())
    }
}

impl Drop for Native {
    fn drop(&mut self) {
        lock(registry()).remove(&self.id);
    }
}

fn triplets(sp: &Sparsity) -> Vec<(usize, usize)> {
    sp.rows
        .iter()
        .copied()
        .zip(sp.cols.iter().copied())
        .collect()
}

/// The four functions, and what each reads and writes.
#[derive(Clone, Copy)]
enum Which {
    Fg,
    GradF,
    JacG,
    HessL,
}

impl Which {
    fn n_in(self) -> CInt {
        match self {
            Which::HessL => 4,
            _ => 2,
        }
    }

    fn n_out(self) -> CInt {
        match self {
            Which::HessL => 1,
            _ => 2,
        }
    }

    fn name_in(self, i: CInt) -> &'static [u8] {
        match i {
            0 => b"x\0",
            1 => b"p\0",
            2 => b"lam_f\0",
            3 => b"lam_g\0",
            _ => b"\0",
        }
    }

    fn name_out(self, i: CInt) -> &'static [u8] {
        match (self, i) {
            (Which::Fg, 0) | (Which::GradF, 0) => b"f\0",
            (Which::Fg, 1) | (Which::JacG, 0) => b"g\0",
            (Which::GradF, 1) => b"grad\0",
            (Which::JacG, 1) => b"jac\0",
            (Which::HessL, 0) => b"hess\0",
            _ => b"\0",
        }
    }

    fn sparsity_in(self, p: &Patterns, i: CInt) -> *const CInt {
        match i {
            0 => p.x.as_ptr(),
            3 => p.g.as_ptr(),
            _ => p.scalar.as_ptr(),
        }
    }

    fn sparsity_out(self, p: &Patterns, i: CInt) -> *const CInt {
        match (self, i) {
            (Which::Fg, 0) | (Which::GradF, 0) => p.scalar.as_ptr(),
            (Which::Fg, 1) | (Which::JacG, 0) => p.g.as_ptr(),
            (Which::GradF, 1) => p.x.as_ptr(),
            (Which::JacG, 1) => p.jac.as_ptr(),
            _ => p.hess.as_ptr(),
        }
    }
}

/// The pattern of every input and output when no handle is pending: 0 × 1.
static EMPTY: [CInt; 4] = [0, 1, 0, 0];

fn pending_sparsity(f: impl FnOnce(&Patterns) -> *const CInt) -> *const CInt {
    // Without a pending handle (someone loaded the symbols on their own) every input and
    // output is empty: no p can name a handle (CasADi passes no values for it), so every
    // evaluation fails, and none reads or writes a buffer of another NLP's size.
    PENDING.with(|p| match p.borrow().as_ref() {
        Some(n) => f(&n.patterns),
        None => EMPTY.as_ptr(),
    })
}

/// The registered handle `p`, if it is one.
fn lookup(p: f64) -> Option<Arc<Native>> {
    if !(p.is_finite() && p >= 1.0 && p.fract() == 0.0 && p < 9.0e15) {
        return None;
    }
    lock(registry()).get(&(p as u64)).and_then(Weak::upgrade)
}

fn all_finite(a: &[f64]) -> bool {
    a.iter().all(|x| x.is_finite())
}

/// `nlp.<method>` timed into slot `k` of the counters; an error becomes the last error.
fn timed<T>(
    s: &mut State,
    k: usize,
    call: impl FnOnce(&mut State) -> gemsmpc_core::Result<T>,
) -> Result<T, ()> {
    let t = Instant::now();
    let out = call(s);
    s.ns[k] += t.elapsed().as_nanos() as u64;
    s.calls[k] += 1;
    out.map_err(|e| s.last_error = Some(format!("{}: {e}", METHODS[k])))
}

impl Native {
    /// f and g at x, from the cache or one `eval_f_g`.
    fn fg(&self, s: &mut State, x: &[f64]) -> Result<(), ()> {
        if s.fg_valid && s.fg_key == x {
            return Ok(());
        }
        s.fg_valid = false;
        let nlp = &self.nlp;
        // the values with the model Jacobians: IPOPT asks for the derivatives at nearly every
        // point whose values it asks for (`Nlp::eval_f_g_ahead`)
        let f = timed(s, 0, |s| lock(nlp).eval_f_g_ahead(x, &mut s.g))?;
        s.f = f;
        s.fg_finite = (f.is_finite(), all_finite(&s.g));
        s.fg_key.clear();
        s.fg_key.extend_from_slice(x);
        s.fg_valid = true;
        Ok(())
    }

    /// ∇f and ∂g/∂x at x (CasADi's order), from the cache or one `eval_grad_jac`.
    fn derivs(&self, s: &mut State, x: &[f64]) -> Result<(), ()> {
        if s.d_valid && s.d_key == x {
            return Ok(());
        }
        s.d_valid = false;
        let nlp = &self.nlp;
        timed(s, 1, |s| {
            let State { grad, jac_raw, .. } = s;
            lock(nlp).eval_grad_jac(x, grad, jac_raw)
        })?;
        let State { jac, jac_raw, .. } = s;
        for (out, &k) in jac.iter_mut().zip(&self.jac_perm) {
            *out = jac_raw[k];
        }
        s.d_finite = (all_finite(&s.grad), all_finite(&s.jac));
        s.d_key.clear();
        s.d_key.extend_from_slice(x);
        s.d_valid = true;
        Ok(())
    }

    /// One evaluation of `which`: 0 on success, 1 on any failure (the last error says which).
    ///
    /// # Safety
    /// `arg` and `res` as CasADi passes them: `arg[i]` points to the dense values of input i
    /// (or is null), `res[i]` to room for output i's nonzeros (or is null).
    unsafe fn eval(&self, which: Which, arg: *const *const f64, res: *const *mut f64) -> i32 {
        let mut guard = lock(&self.state);
        let s = &mut *guard;
        let (nv, nc) = (self.n_vars, self.n_cons);
        let input = |i: usize, n: usize| -> Option<&[f64]> {
            let p = *arg.add(i);
            (!p.is_null()).then(|| std::slice::from_raw_parts(p, n))
        };
        let output = |i: usize| -> *mut f64 { *res.add(i) };
        let write = |dst: *mut f64, src: &[f64]| {
            if !dst.is_null() {
                std::ptr::copy_nonoverlapping(src.as_ptr(), dst, src.len());
            }
        };
        let Some(x) = input(0, nv) else {
            s.last_error = Some("CasADi passed no x".into());
            return 1;
        };
        let fail = |s: &mut State, what: &str| {
            s.last_error = Some(format!("non-finite {what}"));
            1
        };
        match which {
            Which::Fg => {
                if self.fg(s, x).is_err() {
                    return 1;
                }
                if !(s.fg_finite.0 && s.fg_finite.1) {
                    return fail(s, "f or g");
                }
                write(output(0), &[s.f]);
                write(output(1), &s.g);
            }
            Which::GradF | Which::JacG => {
                let part = matches!(which, Which::JacG) as usize;
                if part == 1 && nc == 0 {
                    return 0; // g and ∂g/∂x of an NLP without constraints: nothing to write
                }
                if !output(0).is_null() {
                    if self.fg(s, x).is_err() {
                        return 1;
                    }
                    let ok = [s.fg_finite.0, s.fg_finite.1][part];
                    if !ok {
                        return fail(s, ["f", "g"][part]);
                    }
                    if part == 0 {
                        write(output(0), &[s.f]);
                    } else {
                        write(output(0), &s.g);
                    }
                }
                if self.derivs(s, x).is_err() {
                    return 1;
                }
                if ![s.d_finite.0, s.d_finite.1][part] {
                    return fail(s, ["gradient", "Jacobian"][part]);
                }
                write(output(1), if part == 0 { &s.grad } else { &s.jac });
            }
            Which::HessL => {
                let sigma = input(2, 1).map_or(1.0, |v| v[0]);
                let zeros;
                let lam = match input(3, nc) {
                    Some(l) => l,
                    None => {
                        zeros = vec![0.0; nc];
                        &zeros
                    }
                };
                let nlp = &self.nlp;
                if timed(s, 2, |s| {
                    lock(nlp).eval_hess(x, sigma, lam, &mut s.hess_raw)
                })
                .is_err()
                {
                    return 1;
                }
                if !all_finite(&s.hess_raw) {
                    return fail(s, "Hessian");
                }
                let dst = output(0);
                if !dst.is_null() {
                    for (k, &src) in self.hess_perm.iter().enumerate() {
                        *dst.add(k) = s.hess_raw[src];
                    }
                }
            }
        }
        0
    }
}

/// The evaluation behind every exported function: the handle from p, then `Native::eval`.
///
/// # Safety
/// As [`Native::eval`].
unsafe fn entry(which: Which, arg: *const *const f64, res: *const *mut f64) -> i32 {
    let run = AssertUnwindSafe(|| {
        let p = *arg.add(1);
        if p.is_null() {
            return 1;
        }
        match lookup(*p) {
            Some(native) => native.eval(which, arg, res),
            None => 1,
        }
    });
    // A panic must not unwind into C (it would abort the process): an evaluation error.
    catch_unwind(run).unwrap_or(1)
}

/// The exported C API of one function (`$name`, `$name_n_in`, ...), as CasADi's code
/// generator writes it.
macro_rules! casadi_function {
    ($which:expr, $eval:ident, $n_in:ident, $n_out:ident, $sp_in:ident, $sp_out:ident,
     $name_in:ident, $name_out:ident) => {
        /// # Safety
        /// Called by CasADi with its argument and result arrays (see the module doc).
        #[no_mangle]
        pub unsafe extern "C" fn $eval(
            arg: *const *const f64,
            res: *const *mut f64,
            _iw: *mut CInt,
            _w: *mut f64,
            _mem: i32,
        ) -> i32 {
            entry($which, arg, res)
        }

        #[no_mangle]
        pub extern "C" fn $n_in() -> CInt {
            $which.n_in()
        }

        #[no_mangle]
        pub extern "C" fn $n_out() -> CInt {
            $which.n_out()
        }

        #[no_mangle]
        pub extern "C" fn $sp_in(i: CInt) -> *const CInt {
            pending_sparsity(|p| $which.sparsity_in(p, i))
        }

        #[no_mangle]
        pub extern "C" fn $sp_out(i: CInt) -> *const CInt {
            pending_sparsity(|p| $which.sparsity_out(p, i))
        }

        #[no_mangle]
        pub extern "C" fn $name_in(i: CInt) -> *const std::ffi::c_char {
            $which.name_in(i).as_ptr().cast()
        }

        #[no_mangle]
        pub extern "C" fn $name_out(i: CInt) -> *const std::ffi::c_char {
            $which.name_out(i).as_ptr().cast()
        }
    };
}

casadi_function!(
    Which::Fg,
    gemsmpc_nlp_fg,
    gemsmpc_nlp_fg_n_in,
    gemsmpc_nlp_fg_n_out,
    gemsmpc_nlp_fg_sparsity_in,
    gemsmpc_nlp_fg_sparsity_out,
    gemsmpc_nlp_fg_name_in,
    gemsmpc_nlp_fg_name_out
);
casadi_function!(
    Which::GradF,
    gemsmpc_nlp_grad_f,
    gemsmpc_nlp_grad_f_n_in,
    gemsmpc_nlp_grad_f_n_out,
    gemsmpc_nlp_grad_f_sparsity_in,
    gemsmpc_nlp_grad_f_sparsity_out,
    gemsmpc_nlp_grad_f_name_in,
    gemsmpc_nlp_grad_f_name_out
);
casadi_function!(
    Which::JacG,
    gemsmpc_nlp_jac_g,
    gemsmpc_nlp_jac_g_n_in,
    gemsmpc_nlp_jac_g_n_out,
    gemsmpc_nlp_jac_g_sparsity_in,
    gemsmpc_nlp_jac_g_sparsity_out,
    gemsmpc_nlp_jac_g_name_in,
    gemsmpc_nlp_jac_g_name_out
);
casadi_function!(
    Which::HessL,
    gemsmpc_nlp_hess_l,
    gemsmpc_nlp_hess_l_n_in,
    gemsmpc_nlp_hess_l_n_out,
    gemsmpc_nlp_hess_l_sparsity_in,
    gemsmpc_nlp_hess_l_sparsity_out,
    gemsmpc_nlp_hess_l_name_in,
    gemsmpc_nlp_hess_l_name_out
);
