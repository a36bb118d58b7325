//! bf16 inference kernels for gantrack's generator: weights in bf16, products accumulated in f32.
//!
//! The unit of work is a [`Matmul`]: a fixed weight matrix `W [K, N]` (row-major f32, the layout
//! of `gantrack_infer::inference::GeneratorWeights`: `x·W`, PyTorch gate order i, f, g, o along
//! `N` for the LSTM) converted once, applied to a batch of rows as `c = a·W` or `c += a·W`, the
//! same contract as [`gemm_f32`]. Four kernels implement it:
//!
//! - [`Kernel::OnednnBf16`]: oneDNN's matmul in bf16 with f32 accumulation (AMX or AVX-512-BF16
//!   kernels, chosen by oneDNN), `K` zero-padded to a multiple of 32 (AMX needs it);
//! - [`Kernel::OnednnF32`]: the same primitives in f32 (oneDNN's own f32 kernels: for comparing
//!   and for testing the plumbing on CPUs without bf16);
//! - [`Kernel::EmulatedBf16`]: the bf16 path's arithmetic on any CPU: weights and inputs rounded
//!   to bf16 (round to nearest even) and multiplied in f32. The product of two bf16 values is exact
//!   in f32, so this differs from the hardware kernels only by the order of f32 additions; it is
//!   how the bf16 path's accuracy is measured where the hardware is missing. It is not faster
//!   than f32;
//! - [`Kernel::GemmF32`]: plain f32 through `gemm`, for the layers too small to gain.
//!
//! With a bf16 kernel, the first input columns of a [`Matmul`] can be carried as two bf16 values
//! each (`x = hi + lo`, about 16 significant bits; the weights' rows repeated), and their weights
//! likewise ([`Split`]), for inputs whose rounding the result is sensitive to (the generator's
//! encoded state, the LSTM's hidden state).
//!
//! oneDNN (Debian's `libdnnl2`, v2 C API) is opened at run time ([`ffi`]); [`bf16_status`] says
//! whether the native bf16 path can run here: the CPU has AVX-512-BF16 or AMX-BF16 (and the OS
//! enabled it), the library loads, oneDNN's effective ISA includes native bf16, and a small bf16
//! product agrees with the emulation. Callers use f32 when it reports [`Unavailable`].
//!
//! [`noise::Normals`] is a vectorised, seeded standard-normal generator (the generator's noise).
//!
//! The crate knows nothing of gantrack: `gantrack_infer::inference::GeneratorWeights` builds the
//! generator's products on [`Matmul`]s (which kernel carries which product, and which columns at
//! 16 bits, is decided there), so its recurrence, cell and head stay defined once.

pub mod bf16;
mod cpu;
pub mod ffi;
pub mod matmul;
pub mod noise;
mod runtime;

pub use cpu::CpuFeatures;
pub use matmul::{Carry, Matmul, Split, gemm_f32};
pub use runtime::{Runtime, bf16_status, runtime};

/// Which arithmetic a [`Matmul`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// oneDNN, bf16 inputs and weights, f32 accumulation and output.
    OnednnBf16,
    /// oneDNN in f32.
    OnednnF32,
    /// bf16 rounding of inputs and weights, f32 products (`gemm`): the bf16 path's numerics on any CPU.
    EmulatedBf16,
    /// Plain f32 through `gemm` (gantrack's own f32 kernel): for layers too small to gain from bf16.
    GemmF32,
}

impl Kernel {
    /// Short name for logs and tables.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::OnednnBf16 => "onednn-bf16",
            Kernel::OnednnF32 => "onednn-f32",
            Kernel::EmulatedBf16 => "emulated-bf16",
            Kernel::GemmF32 => "gemm-f32",
        }
    }

    /// Whether the kernel rounds to bf16 (natively or emulated).
    pub fn is_bf16(self) -> bool {
        matches!(self, Kernel::OnednnBf16 | Kernel::EmulatedBf16)
    }
}

/// Why the native bf16 path cannot run here (the caller then uses f32).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unavailable {
    /// Not an x86-64 build.
    #[error("bf16 kernels need x86-64")]
    NotX86,
    /// The CPU (or the OS) lacks both AVX-512-BF16 and AMX-BF16.
    #[error("the CPU has neither AVX-512-BF16 nor AMX-BF16 ({0})")]
    Cpu(CpuFeatures),
    /// The shared library did not load.
    #[error("oneDNN did not load: {reason} (Debian package libdnnl2)")]
    Library {
        /// What the loader said for each name tried.
        reason: String,
    },
    /// The library is not oneDNN 2.x (v3 changed the C API).
    #[error("oneDNN {major}.{minor}.{patch} loaded, this crate needs the 2.x C API")]
    Version {
        /// Major version.
        major: i32,
        /// Minor version.
        minor: i32,
        /// Patch version.
        patch: i32,
    },
    /// An entry point is missing.
    #[error("oneDNN lacks {name}: {reason}")]
    Symbol {
        /// The C function.
        name: &'static str,
        /// The loader's message.
        reason: String,
    },
    /// oneDNN itself would not use native bf16 instructions (`dnnl_get_effective_cpu_isa`).
    #[error("oneDNN's effective ISA {isa:#x} has no native bf16 (needs {needed:#x})")]
    Isa {
        /// The ISA mask oneDNN reports.
        isa: u32,
        /// The mask needed.
        needed: u32,
    },
    /// Creating an engine or a bf16 primitive failed.
    #[error("oneDNN: {0}")]
    Dnnl(String),
    /// A small bf16 product disagreed with the emulation.
    #[error("bf16 self-check failed: relative error {relative_error:e} against the emulation")]
    SelfCheck {
        /// Largest relative error seen.
        relative_error: f64,
    },
}

/// Errors of this crate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The requested kernel cannot run here.
    #[error(transparent)]
    Unavailable(#[from] Unavailable),
    /// A oneDNN call failed.
    #[error("oneDNN {call} failed with status {status}")]
    Dnnl {
        /// The C function.
        call: &'static str,
        /// Its `dnnl_status_t`.
        status: i32,
    },
    /// A buffer does not have the length its dimensions need.
    #[error("buffer {what} has {got} values, expected {expected}")]
    BadLength {
        /// Which buffer.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length the dimensions imply.
        expected: usize,
    },
    /// A dimension is zero or too large.
    #[error("bad shape: {0}")]
    BadShape(String),
}

pub(crate) fn check(what: &'static str, got: usize, expected: usize) -> Result<(), Error> {
    if got == expected { Ok(()) } else { Err(Error::BadLength { what, got, expected }) }
}

/// Whether a test that needs the library or the native bf16 path may pass without it (the
/// policy of every test here, in `tests/` and in `gantrack-infer`'s bf16 tests):
/// - where the CPU has AVX-512-BF16 or AMX-BF16, `GANTRACK_REQUIRE_TOOLS=1` requires both the
///   library and the native bf16 path (CI on such a machine must exercise it);
/// - `GANTRACK_REQUIRE_BF16=1` requires them on any CPU (and then fails where there is no bf16);
/// - otherwise (no bf16 in the CPU, as on CI's 2-core AVX2 runners, where oneDNN is not
///   installed either) the test says on stderr what it could not check and passes: the f32
///   path those machines run is tested everywhere, and the bf16 arithmetic through the exact
///   emulation.
#[doc(hidden)]
pub mod test_policy {
    fn set(var: &str) -> bool {
        std::env::var(var).is_ok_and(|v| v == "1")
    }

    /// Whether this run must exercise the native path (see the module docs).
    pub fn native_required() -> bool {
        set("GANTRACK_REQUIRE_BF16")
            || (set("GANTRACK_REQUIRE_TOOLS") && crate::CpuFeatures::detect().has_native_bf16())
    }

    /// `true` if the library is missing and that is allowed (the caller returns early).
    pub fn library_missing_is_ok() -> bool {
        match crate::runtime() {
            Ok(_) => false,
            Err(e) if native_required() => {
                panic!("oneDNN is required here (the CPU has bf16, or GANTRACK_REQUIRE_BF16=1): {e}")
            }
            Err(e) => {
                eprintln!("NOT CHECKED (oneDNN missing; not required on this CPU): {e}");
                true
            }
        }
    }

    /// `true` if the native bf16 path is missing and that is allowed.
    pub fn bf16_missing_is_ok() -> bool {
        match crate::bf16_status() {
            Ok(()) => false,
            Err(e) if native_required() => panic!("the native bf16 path is required here: {e}"),
            Err(e) => {
                eprintln!("NOT CHECKED (no native bf16 here): {e}");
                true
            }
        }
    }
}
