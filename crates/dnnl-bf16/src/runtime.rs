//! The loaded library, its CPU engine, owned oneDNN handles and per-thread state (stream,
//! conversion and scratchpad buffers).

use std::cell::RefCell;
use std::ffi::{CStr, c_char, c_int, c_void};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicI32, Ordering};

use crate::cpu::CpuFeatures;
use crate::ffi::{self, Api};
use crate::{Error, Unavailable};

/// The process-wide oneDNN state: the library's entry points and one CPU engine.
pub struct Runtime {
    pub(crate) api: Api,
    pub(crate) engine: ffi::Engine,
    cpu: CpuFeatures,
}

// SAFETY: a oneDNN engine is immutable after creation and documented as safe to use from
// several threads at once; `Api` holds only function pointers and the open library.
unsafe impl Send for Runtime {}
// SAFETY: as above; nothing in `Runtime` is mutated after construction.
unsafe impl Sync for Runtime {}

/// Environment variable naming the library file to open instead of the default sonames.
pub const LIBRARY_ENV: &str = "GANTRACK_DNNL_LIBRARY";

static RUNTIME: OnceLock<Result<Runtime, Unavailable>> = OnceLock::new();
static BF16: OnceLock<Result<(), Unavailable>> = OnceLock::new();
/// Threads per oneDNN call (OpenMP team size of the calling thread).
static THREADS: AtomicI32 = AtomicI32::new(1);

/// The loaded library (opened on the first call; the result is kept for the process).
pub fn runtime() -> Result<&'static Runtime, Unavailable> {
    RUNTIME.get_or_init(Runtime::load).as_ref().map_err(Clone::clone)
}

/// Whether [`crate::Kernel::OnednnBf16`] can run here (checked once per process): CPU support,
/// the library, oneDNN's effective ISA and a numerical self-check against the emulation.
pub fn bf16_status() -> Result<(), Unavailable> {
    BF16.get_or_init(|| {
        if !cfg!(target_arch = "x86_64") {
            return Err(Unavailable::NotX86);
        }
        let cpu = CpuFeatures::detect();
        if !cpu.has_native_bf16() {
            return Err(Unavailable::Cpu(cpu));
        }
        let rt = runtime()?;
        let isa = rt.effective_isa();
        if isa & ffi::ISA_AVX512_CORE_BF16 != ffi::ISA_AVX512_CORE_BF16 {
            return Err(Unavailable::Isa { isa, needed: ffi::ISA_AVX512_CORE_BF16 });
        }
        crate::matmul::self_check()
    })
    .clone()
}

impl Runtime {
    fn load() -> Result<Self, Unavailable> {
        let path = std::env::var(LIBRARY_ENV).ok();
        let api = Api::load(path.as_deref())?;
        let mut engine = std::ptr::null_mut();
        // SAFETY: `engine` is a valid out-pointer; index 0 is the only CPU engine.
        let status = unsafe { (api.engine_create)(&mut engine, ffi::ENGINE_CPU, 0) };
        if status != ffi::SUCCESS {
            return Err(Unavailable::Dnnl(format!("dnnl_engine_create failed with status {status}")));
        }
        Ok(Self { api, engine, cpu: CpuFeatures::detect() })
    }

    /// `(major, minor, patch)` of the library.
    pub fn version(&self) -> (i32, i32, i32) {
        self.api.version_triple()
    }

    /// `dnnl_get_effective_cpu_isa()`: the instruction sets oneDNN dispatches to (a bit mask).
    pub fn effective_isa(&self) -> u32 {
        // SAFETY: a query without arguments.
        unsafe { (self.api.get_effective_cpu_isa)() as u32 }
    }

    /// The CPU's features.
    pub fn cpu(&self) -> CpuFeatures {
        self.cpu
    }

    /// Sets the number of threads each oneDNN call may use (default 1: the callers parallelise
    /// across scenes, and on the 2-core target one thread per call is fastest).
    pub fn set_threads(n: usize) {
        THREADS.store(n.clamp(1, 1024) as i32, Ordering::Relaxed);
    }

    pub(crate) fn call(&self, call: &'static str, status: ffi::Status) -> Result<(), Error> {
        if status == ffi::SUCCESS { Ok(()) } else { Err(Error::Dnnl { call, status }) }
    }
}

/// An owned oneDNN handle, released with its destroy function.
pub(crate) struct Handle {
    pub(crate) raw: *mut c_void,
    destroy: unsafe extern "C" fn(*mut c_void) -> ffi::Status,
}

impl Handle {
    pub(crate) fn new(raw: *mut c_void, destroy: unsafe extern "C" fn(*mut c_void) -> ffi::Status) -> Self {
        Self { raw, destroy }
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        if !self.raw.is_null() {
            // SAFETY: `raw` was created by the matching create function, is owned by this
            // handle only and is destroyed once.
            unsafe { (self.destroy)(self.raw) };
        }
    }
}

// SAFETY: oneDNN primitives, primitive descriptors and memory objects may be used from any
// thread; this crate never mutates a shared one after creation (each call creates its own
// memory objects for its own buffers).
unsafe impl Send for Handle {}
// SAFETY: as above; execution of one primitive from several threads at once is allowed by
// oneDNN when each call has its own stream and scratchpad, which `Local` provides.
unsafe impl Sync for Handle {}

/// A primitive descriptor's implementation name (`dnnl_query_impl_info_str`), e.g. `brg:avx512_core_amx`.
pub(crate) fn impl_name(rt: &Runtime, pd: *mut c_void) -> String {
    let mut name: *const c_char = std::ptr::null();
    // SAFETY: the query writes one `const char *` into `name`; the string belongs to the
    // primitive descriptor, which outlives this call, and is copied before returning.
    let status = unsafe {
        (rt.api.primitive_desc_query)(pd, ffi::QUERY_IMPL_INFO_STR, 0, (&mut name as *mut *const c_char).cast())
    };
    if status != ffi::SUCCESS || name.is_null() {
        return String::from("?");
    }
    // SAFETY: oneDNN returned a NUL-terminated string that lives as long as the descriptor.
    unsafe { CStr::from_ptr(name) }.to_string_lossy().into_owned()
}

/// 64-byte aligned scratch space.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
pub(crate) struct Line(pub(crate) [u8; 64]);

/// Per-thread state: a stream on the engine, the bf16 copy of a call's input, oneDNN's scratchpad.
pub(crate) struct Local {
    pub(crate) stream: ffi::Stream,
    pub(crate) src_bf16: Vec<u16>,
    pub(crate) src_f32: Vec<f32>,
    scratchpad: Vec<Line>,
    threads: c_int,
}

impl Local {
    /// A scratchpad of at least `bytes` bytes, 64-byte aligned.
    pub(crate) fn scratchpad(&mut self, bytes: usize) -> *mut c_void {
        let lines = bytes.div_ceil(64).max(1);
        if self.scratchpad.len() < lines {
            self.scratchpad.resize(lines, Line([0; 64]));
        }
        self.scratchpad.as_mut_ptr().cast()
    }
}

impl Drop for Local {
    fn drop(&mut self) {
        if !self.stream.is_null()
            && let Ok(rt) = runtime()
        {
            // SAFETY: the stream was created by this thread's `Local` and is destroyed once.
            unsafe { (rt.api.stream_destroy)(self.stream) };
        }
    }
}

thread_local! {
    static LOCAL: RefCell<Local> = const {
        RefCell::new(Local {
            stream: std::ptr::null_mut(),
            src_bf16: Vec::new(),
            src_f32: Vec::new(),
            scratchpad: Vec::new(),
            threads: 0,
        })
    };
}

/// Runs `f` with this thread's state (stream created and OpenMP team size set on first use).
pub(crate) fn with_local<R>(rt: &Runtime, f: impl FnOnce(&mut Local) -> Result<R, Error>) -> Result<R, Error> {
    LOCAL.with(|cell| {
        let mut local = cell.try_borrow_mut().map_err(|_| Error::BadShape("re-entrant call on one thread".into()))?;
        if local.stream.is_null() {
            let mut stream = std::ptr::null_mut();
            // SAFETY: `stream` is a valid out-pointer and the engine lives for the process.
            let status = unsafe { (rt.api.stream_create)(&mut stream, rt.engine, ffi::STREAM_DEFAULT_FLAGS) };
            rt.call("dnnl_stream_create", status)?;
            local.stream = stream;
        }
        let threads = THREADS.load(Ordering::Relaxed);
        if local.threads != threads {
            if let Some(set) = rt.api.omp_set_num_threads {
                // SAFETY: sets the calling thread's OpenMP team size; no other effect.
                unsafe { set(threads) };
            }
            local.threads = threads;
        }
        f(&mut local)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// oneDNN (Debian's build) runs its parallel regions on OpenMP; without the team size set
    /// per calling thread, every call would use all cores and oversubscribe the worker pool.
    #[test]
    fn the_openmp_team_size_can_be_set() {
        if crate::test_policy::library_missing_is_ok() {
            return;
        }
        let rt = runtime().unwrap_or_else(|e| panic!("{e}"));
        assert!(rt.api.omp_set_num_threads.is_some(), "omp_set_num_threads not found beside oneDNN");
        assert_eq!(rt.version().0, 2);
    }
}
