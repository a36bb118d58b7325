//! The part of oneDNN's v2 C API (`dnnl.h`, Debian's `libdnnl2` 2.6) this crate calls, resolved
//! from the shared library at run time.
//!
//! The library is opened with `dlopen` (through `libloading`) rather than linked, so the crate
//! builds without oneDNN's headers and a binary runs where the library is missing; every entry
//! point is looked up once and kept as a plain function pointer next to the open library.
//!
//! Descriptors that oneDNN fills in place (`dnnl_memory_desc_t`, `dnnl_matmul_desc_t`) are
//! opaque, over-sized and 8-byte aligned byte blobs here: the C functions write and read only
//! the leading `sizeof` bytes (696 and 2,800 in 2.6, checked by the crate's tests against a C
//! compiler when the headers are installed), and descriptors owned by a primitive descriptor
//! are only ever used through the pointer oneDNN returns, never copied.

use std::ffi::{c_char, c_int, c_void};

use crate::Unavailable;

/// `dnnl_status_t`.
pub type Status = c_int;
/// Opaque handle types.
pub type Engine = *mut c_void;
/// `dnnl_stream_t`.
pub type Stream = *mut c_void;
/// `dnnl_memory_t`.
pub type Memory = *mut c_void;
/// `dnnl_primitive_desc_t`.
pub type PrimitiveDesc = *mut c_void;
/// `dnnl_primitive_t`.
pub type Primitive = *mut c_void;
/// `dnnl_primitive_attr_t`.
pub type Attr = *mut c_void;
/// `dnnl_post_ops_t`.
pub type PostOps = *mut c_void;

/// `dnnl_dims_t`: `int64_t[DNNL_MAX_NDIMS]`.
pub type Dims = [i64; 12];

/// `dnnl_memory_desc_t` as an opaque blob (696 bytes in oneDNN 2.6).
#[repr(C, align(8))]
pub struct MemoryDesc(pub [u8; 1024]);

impl MemoryDesc {
    pub fn zeroed() -> Self {
        MemoryDesc([0; 1024])
    }
}

/// `dnnl_matmul_desc_t` as an opaque blob (2,800 bytes in oneDNN 2.6).
#[repr(C, align(8))]
pub struct MatmulDesc(pub [u8; 4096]);

/// `dnnl_exec_arg_t`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct ExecArg {
    pub arg: c_int,
    pub memory: Memory,
}

/// `dnnl_version_t`.
#[repr(C)]
pub struct Version {
    pub major: c_int,
    pub minor: c_int,
    pub patch: c_int,
    pub hash: *const c_char,
    pub cpu_runtime: u32,
    pub gpu_runtime: u32,
}

pub const SUCCESS: Status = 0;
pub const DT_BF16: c_int = 2;
pub const DT_F32: c_int = 3;
pub const TAG_ANY: c_int = 1;
pub const TAG_AB: c_int = 3;
pub const ENGINE_CPU: c_int = 1;
pub const STREAM_DEFAULT_FLAGS: u32 = 1;
pub const QUERY_IMPL_INFO_STR: c_int = 8;
pub const QUERY_WEIGHTS_MD: c_int = 131;
pub const QUERY_SCRATCHPAD_MD: c_int = 136;
pub const SCRATCHPAD_MODE_USER: c_int = 1;
pub const ELTWISE_RELU: c_int = 0x1f;
pub const ARG_SRC: c_int = 1;
pub const ARG_DST: c_int = 17;
pub const ARG_WEIGHTS: c_int = 33;
pub const ARG_BIAS: c_int = 41;
pub const ARG_SCRATCHPAD: c_int = 80;
/// `dnnl_cpu_isa_avx512_core_bf16`: the ISA bits oneDNN needs for native bf16 dot products.
pub const ISA_AVX512_CORE_BF16: u32 = 0xe7;
/// `dnnl_cpu_isa_avx512_core_amx`.
pub const ISA_AVX512_CORE_AMX: u32 = 0x3e7;

/// Declares [`Api`] (one function pointer per entry point) and its resolver from one list, so
/// each entry point's name, symbol and C signature are written once.
macro_rules! dnnl_api {
    ($($field:ident = $symbol:literal : $ty:ty),* $(,)?) => {
        /// The entry points, resolved from one open library.
        pub struct Api {
            $(#[doc = concat!("`", $symbol, "`.")] pub $field: $ty,)*
            /// `omp_set_num_threads` of the OpenMP runtime oneDNN was built with (Debian: libgomp),
            /// if the process has it: sets the calling thread's team size for oneDNN's parallel regions.
            pub omp_set_num_threads: Option<unsafe extern "C" fn(c_int)>,
            /// Keeps the code behind the pointers above mapped.
            _library: libloading::Library,
        }

        impl Api {
            fn resolve(library: libloading::Library) -> Result<Self, Unavailable> {
                $(
                    // SAFETY: the symbol is the oneDNN v2 C API function of that name, and the
                    // field's type is its C signature as declared in `dnnl.h` 2.6 (oneDNN keeps the
                    // v2 ABI stable across 2.x; the version was checked before this lookup).
                    let $field: $ty = *unsafe { library.get::<$ty>(concat!($symbol, "\0").as_bytes()) }
                        .map_err(|e| Unavailable::Symbol { name: $symbol, reason: e.to_string() })?;
                )*
                // SAFETY: `omp_set_num_threads(int)` is the OpenMP API function of that signature;
                // it is found through the library's own dependencies (libgomp) when oneDNN was
                // built with OpenMP.
                let omp_set_num_threads =
                    unsafe { library.get::<unsafe extern "C" fn(c_int)>(b"omp_set_num_threads\0") }.ok().map(|s| *s);
                Ok(Self { $($field,)* omp_set_num_threads, _library: library })
            }
        }
    };
}

dnnl_api! {
    version = "dnnl_version": unsafe extern "C" fn() -> *const Version,
    get_effective_cpu_isa = "dnnl_get_effective_cpu_isa": unsafe extern "C" fn() -> c_int,
    engine_create = "dnnl_engine_create": unsafe extern "C" fn(*mut Engine, c_int, usize) -> Status,
    stream_create = "dnnl_stream_create": unsafe extern "C" fn(*mut Stream, Engine, u32) -> Status,
    stream_destroy = "dnnl_stream_destroy": unsafe extern "C" fn(Stream) -> Status,
    memory_desc_init_by_tag = "dnnl_memory_desc_init_by_tag":
        unsafe extern "C" fn(*mut MemoryDesc, c_int, *const i64, c_int, c_int) -> Status,
    memory_desc_get_size = "dnnl_memory_desc_get_size": unsafe extern "C" fn(*const MemoryDesc) -> usize,
    memory_desc_equal = "dnnl_memory_desc_equal": unsafe extern "C" fn(*const MemoryDesc, *const MemoryDesc) -> c_int,
    memory_create = "dnnl_memory_create":
        unsafe extern "C" fn(*mut Memory, *const MemoryDesc, Engine, *mut c_void) -> Status,
    memory_destroy = "dnnl_memory_destroy": unsafe extern "C" fn(Memory) -> Status,
    matmul_desc_init = "dnnl_matmul_desc_init": unsafe extern "C" fn(
        *mut MatmulDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
    ) -> Status,
    primitive_attr_create = "dnnl_primitive_attr_create": unsafe extern "C" fn(*mut Attr) -> Status,
    primitive_attr_destroy = "dnnl_primitive_attr_destroy": unsafe extern "C" fn(Attr) -> Status,
    primitive_attr_set_scratchpad_mode = "dnnl_primitive_attr_set_scratchpad_mode":
        unsafe extern "C" fn(Attr, c_int) -> Status,
    primitive_attr_set_post_ops = "dnnl_primitive_attr_set_post_ops": unsafe extern "C" fn(Attr, PostOps) -> Status,
    post_ops_create = "dnnl_post_ops_create": unsafe extern "C" fn(*mut PostOps) -> Status,
    post_ops_destroy = "dnnl_post_ops_destroy": unsafe extern "C" fn(PostOps) -> Status,
    post_ops_append_sum = "dnnl_post_ops_append_sum": unsafe extern "C" fn(PostOps, f32) -> Status,
    post_ops_append_eltwise = "dnnl_post_ops_append_eltwise":
        unsafe extern "C" fn(PostOps, f32, c_int, f32, f32) -> Status,
    primitive_desc_create = "dnnl_primitive_desc_create":
        unsafe extern "C" fn(*mut PrimitiveDesc, *const c_void, Attr, Engine, PrimitiveDesc) -> Status,
    reorder_primitive_desc_create = "dnnl_reorder_primitive_desc_create":
        unsafe extern "C" fn(*mut PrimitiveDesc, *const MemoryDesc, Engine, *const MemoryDesc, Engine, Attr) -> Status,
    primitive_desc_query = "dnnl_primitive_desc_query":
        unsafe extern "C" fn(PrimitiveDesc, c_int, c_int, *mut c_void) -> Status,
    primitive_desc_query_md = "dnnl_primitive_desc_query_md":
        unsafe extern "C" fn(PrimitiveDesc, c_int, c_int) -> *const MemoryDesc,
    primitive_desc_destroy = "dnnl_primitive_desc_destroy": unsafe extern "C" fn(PrimitiveDesc) -> Status,
    primitive_create = "dnnl_primitive_create": unsafe extern "C" fn(*mut Primitive, PrimitiveDesc) -> Status,
    primitive_execute = "dnnl_primitive_execute":
        unsafe extern "C" fn(Primitive, Stream, c_int, *const ExecArg) -> Status,
    primitive_destroy = "dnnl_primitive_destroy": unsafe extern "C" fn(Primitive) -> Status,
}

/// File names tried in order when no path is given: the runtime package's soname first.
pub const LIBRARY_NAMES: [&str; 2] = ["libdnnl.so.2", "libdnnl.so"];

impl Api {
    /// Opens the library at `path` (or the first of [`LIBRARY_NAMES`] that loads) and resolves
    /// every entry point; a v3 library (which removed the `*_desc_init` functions) or a missing
    /// symbol is reported as unavailable.
    pub fn load(path: Option<&str>) -> Result<Self, Unavailable> {
        let names: Vec<&str> = match path {
            Some(p) => vec![p],
            None => LIBRARY_NAMES.to_vec(),
        };
        let mut failures = Vec::new();
        let mut library = None;
        for name in &names {
            // SAFETY: loading oneDNN runs its static initialisers, which only set up its
            // internal state (and the OpenMP runtime it links); no Rust invariants are involved.
            match unsafe { libloading::Library::new(name) } {
                Ok(lib) => {
                    library = Some(lib);
                    break;
                }
                Err(e) => failures.push(format!("{name}: {e}")),
            }
        }
        let library = library.ok_or_else(|| Unavailable::Library { reason: failures.join("; ") })?;
        {
            // SAFETY: `dnnl_version` takes no arguments and returns a pointer to a static struct
            // of the declared layout (unchanged since oneDNN 1.0).
            let version = *unsafe { library.get::<unsafe extern "C" fn() -> *const Version>(b"dnnl_version\0") }
                .map_err(|e| Unavailable::Symbol { name: "dnnl_version", reason: e.to_string() })?;
            // SAFETY: as above.
            let v = unsafe { &*version() };
            if v.major != 2 {
                return Err(Unavailable::Version { major: v.major, minor: v.minor, patch: v.patch });
            }
        }
        Self::resolve(library)
    }

    /// `(major, minor, patch)` of the loaded library.
    pub fn version_triple(&self) -> (i32, i32, i32) {
        // SAFETY: as in `load`: a pointer to a static struct of the declared layout.
        let v = unsafe { &*(self.version)() };
        (v.major, v.minor, v.patch)
    }
}
