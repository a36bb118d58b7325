//! A weight matrix converted once and applied to batches of rows: `c = a·W + bias` or
//! `c += a·W + bias`, optionally followed by ReLU.
//!
//! oneDNN primitives are created for one shape, so a [`Matmul`] keeps one primitive per row
//! count (and accumulate flag) it has seen, created on first use and shared by all threads; the
//! weights are reordered once into the layout the primitive asks for (for AMX a VNNI-blocked
//! bf16 layout) and shared by every primitive that asks for the same layout. Each call creates
//! its own memory objects over the caller's buffers and uses its thread's stream and
//! scratchpad, so one `Matmul` can serve several threads at once.

use std::cell::RefCell;
use std::ffi::c_void;
use std::sync::{Arc, Mutex};

use crate::bf16;
use crate::ffi::{self, MemoryDesc};
use crate::runtime::{Handle, Line, Local, Runtime, impl_name, runtime, with_local};
use crate::{Error, Kernel, Unavailable, check};

/// Largest accepted dimension (rows, K or N): far above the generator's sizes, small enough that
/// products of dimensions cannot overflow.
const MAX_DIM: usize = 1 << 24;
/// Primitives kept per [`Matmul`] (distinct row counts); the oldest is dropped beyond this.
const MAX_PRIMITIVES: usize = 64;

/// A weight matrix `W [K, N]` ready for [`Matmul::apply`].
pub struct Matmul {
    kernel: Kernel,
    k: usize,
    n: usize,
    inner: Inner,
}

impl std::fmt::Debug for Matmul {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Matmul").field("kernel", &self.kernel).field("k", &self.k).field("n", &self.n).finish()
    }
}

enum Inner {
    Onednn(Onednn),
    Portable(Portable),
}

/// Input columns a bf16 kernel carries at 16 bits, as two bf16 values `hi + lo` each (the
/// weights' rows repeated): rounding them would cost more accuracy than their share of `K`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Split {
    /// The first `columns` input columns are split.
    pub columns: usize,
    /// Their weights are carried at 16 bits too (`x_hi w_hi + x_lo w_hi + x_hi w_lo`: three
    /// copies of the columns instead of two).
    pub weights: bool,
}

impl Split {
    /// Nothing split.
    pub const NONE: Split = Split { columns: 0, weights: false };

    /// Extra `K` the split adds.
    pub fn extra(&self) -> usize {
        self.columns * (1 + self.weights as usize)
    }
}

/// How a bf16 kernel carries a group of input columns (a [`Split`] of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carry {
    /// Rounded to bf16.
    Bf16,
    /// Inputs at 16 bits (two bf16 values), weights in bf16: the group's share of `K` doubles.
    Inputs16,
    /// Inputs and weights at 16 bits: the group's share of `K` triples.
    InputsAndWeights16,
}

impl Carry {
    /// The split of the first `columns` input columns.
    pub fn split(self, columns: usize) -> Split {
        match self {
            Carry::Bf16 => Split::NONE,
            Carry::Inputs16 => Split { columns, weights: false },
            Carry::InputsAndWeights16 => Split { columns, weights: true },
        }
    }
}

/// How the input columns map onto the primitive's `K`:
/// `[hi(x[..c]), x[c..], lo(x[..c]), (hi(x[..c])), 0]` for `c` split columns.
#[derive(Debug, Clone, Copy)]
struct Layout {
    k: usize,
    split: Split,
    /// `k + split.extra()`, padded to a multiple of 32 for the native bf16 kernel.
    k_pad: usize,
}

impl Layout {
    /// `weights [k, n]` as `[W; W[..c]; (W[..c] - round(W[..c])); 0] [k_pad, n]`.
    fn weights(&self, weights: &[f32], n: usize) -> Vec<f32> {
        let c = self.split.columns * n;
        let mut w = Vec::with_capacity(self.k_pad * n);
        w.extend_from_slice(weights);
        w.extend_from_slice(&weights[..c]);
        if self.split.weights {
            w.extend(weights[..c].iter().map(|&v| v - bf16::round(v)));
        }
        w.resize(self.k_pad * n, 0.0);
        w
    }

    fn convert(&self, a: &[f32], rows: usize, dst: &mut [u16]) {
        bf16::convert_rows(a, rows, self.k, self.split.columns, self.split.weights, self.k_pad, dst);
    }
}

impl Matmul {
    /// Prepares `weights` (`[k, n]` row-major f32), an optional `bias [n]` added to every row,
    /// and whether ReLU follows, for `kernel`.
    pub fn new(
        kernel: Kernel,
        (k, n): (usize, usize),
        weights: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) -> Result<Self, Error> {
        Self::with_split(kernel, (k, n), weights, bias, relu, Split::NONE)
    }

    /// As [`Matmul::new`], with input columns carried at 16 bits by the bf16 kernels (f32
    /// kernels ignore `split`).
    pub fn with_split(
        kernel: Kernel,
        (k, n): (usize, usize),
        weights: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
        split: Split,
    ) -> Result<Self, Error> {
        if k == 0 || n == 0 || k > MAX_DIM || n > MAX_DIM || split.columns > k {
            return Err(Error::BadShape(format!("weights {k} x {n}, {} split columns", split.columns)));
        }
        check("weights", weights.len(), k * n)?;
        if let Some(b) = bias {
            check("bias", b.len(), n)?;
        }
        let split = if kernel.is_bf16() { split } else { Split::NONE };
        let k_eff = k + split.extra();
        let k_pad = if kernel == Kernel::OnednnBf16 { k_eff.div_ceil(32) * 32 } else { k_eff };
        let layout = Layout { k, split, k_pad };
        let inner = match kernel {
            Kernel::EmulatedBf16 => Inner::Portable(Portable::new(layout, n, weights, bias, relu, true)),
            Kernel::GemmF32 => Inner::Portable(Portable::new(layout, n, weights, bias, relu, false)),
            Kernel::OnednnBf16 => {
                crate::bf16_status()?;
                Inner::Onednn(Onednn::new(runtime()?, ffi::DT_BF16, layout, n, weights, bias, relu)?)
            }
            Kernel::OnednnF32 => Inner::Onednn(Onednn::new(runtime()?, ffi::DT_F32, layout, n, weights, bias, relu)?),
        };
        Ok(Self { kernel, k, n, inner })
    }

    /// The kernel.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// `(K, N)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// `c = a·W (+ bias)` for `a [rows, K]`, `c [rows, N]`; with `accumulate`, `c += a·W (+ bias)`.
    /// ReLU, if configured, applies to the whole result.
    pub fn apply(&self, a: &[f32], rows: usize, c: &mut [f32], accumulate: bool) -> Result<(), Error> {
        if rows > MAX_DIM {
            return Err(Error::BadShape(format!("{rows} rows")));
        }
        check("lhs", a.len(), rows * self.k)?;
        check("dst", c.len(), rows * self.n)?;
        if rows == 0 {
            return Ok(());
        }
        match &self.inner {
            Inner::Onednn(m) => m.apply(a, rows, c, accumulate),
            Inner::Portable(m) => m.apply(a, rows, c, accumulate),
        }
    }

    /// The name of the oneDNN implementation used for `rows` rows (creating its primitive if
    /// needed), e.g. `brg:avx512_core_amx`; `emulated` for the emulation.
    pub fn implementation(&self, rows: usize, accumulate: bool) -> Result<String, Error> {
        match &self.inner {
            Inner::Onednn(m) => {
                let prim = m.primitive(rows, accumulate)?;
                Ok(impl_name(m.rt, prim.pd.raw))
            }
            Inner::Portable(m) => Ok(if m.emulate { "emulated" } else { "gemm" }.into()),
        }
    }
}

/// Row-major `c = a·b` or `c += a·b` in f32 through `gemm` (one thread) for `a [m, k]`,
/// `b [k, n]`, `c [m, n]`: the one f32 product of gantrack's inference path.
pub fn gemm_f32(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> Result<(), Error> {
    check("lhs", a.len(), m * k)?;
    check("rhs", b.len(), k * n)?;
    check("dst", c.len(), m * n)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: the three slices were checked above to hold exactly the row-major m×k, k×n and
    // m×n matrices the strides describe, and `c` is exclusively borrowed.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    Ok(())
}

fn epilogue(c: &mut [f32], n: usize, bias: Option<&[f32]>, relu: bool) {
    if let Some(b) = bias {
        for row in c.chunks_exact_mut(n) {
            for (v, b) in row.iter_mut().zip(b) {
                *v += b;
            }
        }
    }
    if relu {
        for v in c.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

/// f32 products through `gemm`; with `emulate`, of weights and inputs rounded to bf16 (the bf16
/// kernels' numerics on any CPU).
struct Portable {
    layout: Layout,
    n: usize,
    weights: Vec<f32>,
    bias: Option<Vec<f32>>,
    relu: bool,
    emulate: bool,
}

thread_local! {
    static ROUNDED: RefCell<(Vec<u16>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

impl Portable {
    fn new(layout: Layout, n: usize, weights: &[f32], bias: Option<&[f32]>, relu: bool, emulate: bool) -> Self {
        let mut w = layout.weights(weights, n);
        if emulate {
            bf16::round_in_place(&mut w);
        }
        Self { layout, n, weights: w, bias: bias.map(<[f32]>::to_vec), relu, emulate }
    }

    fn apply(&self, a: &[f32], rows: usize, c: &mut [f32], accumulate: bool) -> Result<(), Error> {
        let Layout { k, k_pad, .. } = self.layout;
        if self.emulate {
            ROUNDED.with(|buf| {
                let mut buf =
                    buf.try_borrow_mut().map_err(|_| Error::BadShape("re-entrant call on one thread".into()))?;
                let (bits, x) = &mut *buf;
                bits.resize(rows * k_pad, 0);
                self.layout.convert(a, rows, bits);
                x.clear();
                x.extend(bits.iter().map(|&b| bf16::from_bits(b)));
                gemm_f32((rows, k_pad, self.n), x, &self.weights, c, accumulate)?;
                Ok::<(), Error>(())
            })?;
        } else {
            gemm_f32((rows, k, self.n), a, &self.weights, c, accumulate)?;
        }
        epilogue(c, self.n, self.bias.as_deref(), self.relu);
        Ok(())
    }
}

/// Weights reordered into one primitive layout.
struct Packed {
    /// The primitive descriptor that owns `md` (kept alive for it).
    _pd: Arc<Handle>,
    md: *const MemoryDesc,
    /// The reordered weights (`mem` points into it).
    _data: Vec<Line>,
    mem: Handle,
}

// SAFETY: `md` points into the primitive descriptor kept alive by `_pd`, and neither the
// descriptor nor the buffer behind `mem` is mutated after the reorder that filled it.
unsafe impl Send for Packed {}
// SAFETY: as above.
unsafe impl Sync for Packed {}

/// Primitives by `(rows, accumulate)`, oldest first.
type PrimitiveCache = Vec<((usize, bool), Arc<Prim>)>;

/// One primitive for one row count.
struct Prim {
    pd: Arc<Handle>,
    prim: Handle,
    packed: Arc<Packed>,
    src_md: Box<MemoryDesc>,
    dst_md: Box<MemoryDesc>,
    scratchpad_bytes: usize,
}

struct Onednn {
    rt: &'static Runtime,
    dtype: std::ffi::c_int,
    layout: Layout,
    n: usize,
    /// `[k_pad, n]` f32, the source of every reorder.
    plain: Vec<f32>,
    bias: Option<(Vec<f32>, Box<MemoryDesc>, Handle)>,
    relu: bool,
    packs: Mutex<Vec<Arc<Packed>>>,
    prims: Mutex<PrimitiveCache>,
}

// SAFETY: the bias memory object only points at `bias.0`, which is never mutated or moved after
// construction (the Vec is not touched again); everything else is plain data or guarded by mutexes.
unsafe impl Send for Onednn {}
// SAFETY: as above.
unsafe impl Sync for Onednn {}

fn plain_md(
    rt: &Runtime,
    dims: [usize; 2],
    dtype: std::ffi::c_int,
    tag: std::ffi::c_int,
) -> Result<Box<MemoryDesc>, Error> {
    let mut md = Box::new(MemoryDesc::zeroed());
    let mut d: ffi::Dims = [0; 12];
    d[0] = dims[0] as i64;
    d[1] = dims[1] as i64;
    // SAFETY: `md` is a writable blob larger than `dnnl_memory_desc_t`; `d` holds 12 dims.
    let status = unsafe { (rt.api.memory_desc_init_by_tag)(&mut *md, 2, d.as_ptr(), dtype, tag) };
    rt.call("dnnl_memory_desc_init_by_tag", status)?;
    Ok(md)
}

/// A memory object over `handle`.
///
/// # Safety
/// `md` must be a valid initialised descriptor, and `handle` must point to a buffer of at least
/// `dnnl_memory_desc_get_size(md)` bytes that stays valid (and is written only through oneDNN
/// calls that use the object) for as long as the returned object is used.
unsafe fn memory(rt: &Runtime, md: *const MemoryDesc, handle: *mut c_void) -> Result<Handle, Error> {
    let mut mem = std::ptr::null_mut();
    // SAFETY: the caller's contract above; `mem` is a valid out-pointer.
    let status = unsafe { (rt.api.memory_create)(&mut mem, md, rt.engine, handle) };
    rt.call("dnnl_memory_create", status)?;
    Ok(Handle::new(mem, rt.api.memory_destroy))
}

impl Onednn {
    fn new(
        rt: &'static Runtime,
        dtype: std::ffi::c_int,
        layout: Layout,
        n: usize,
        weights: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) -> Result<Self, Error> {
        let plain = layout.weights(weights, n);
        let bias = match bias {
            Some(b) => {
                let data = b.to_vec();
                let md = plain_md(rt, [1, n], ffi::DT_F32, ffi::TAG_AB)?;
                // SAFETY: `md` describes `[1, n]` f32, which `data` holds; the Vec's buffer is
                // kept with the memory object and never written or moved.
                let mem = unsafe { memory(rt, &*md, data.as_ptr() as *mut c_void) }?;
                Some((data, md, mem))
            }
            None => None,
        };
        let m = Self {
            rt,
            dtype,
            layout,
            n,
            plain,
            bias,
            relu,
            packs: Mutex::new(Vec::new()),
            prims: Mutex::new(Vec::new()),
        };
        // Fail here, not at the first call, if this shape has no implementation.
        m.primitive(1, false)?;
        Ok(m)
    }

    fn primitive(&self, rows: usize, accumulate: bool) -> Result<Arc<Prim>, Error> {
        let key = (rows, accumulate);
        {
            let prims = self.prims.lock().map_err(|_| Error::BadShape("poisoned primitive cache".into()))?;
            if let Some((_, p)) = prims.iter().find(|(k, _)| *k == key) {
                return Ok(Arc::clone(p));
            }
        }
        let prim = Arc::new(self.create(rows, accumulate)?);
        let mut prims = self.prims.lock().map_err(|_| Error::BadShape("poisoned primitive cache".into()))?;
        if prims.len() >= MAX_PRIMITIVES {
            prims.remove(0);
        }
        prims.push((key, Arc::clone(&prim)));
        Ok(prim)
    }

    fn create(&self, rows: usize, accumulate: bool) -> Result<Prim, Error> {
        let rt = self.rt;
        let api = &rt.api;
        let src_md = plain_md(rt, [rows, self.layout.k_pad], self.dtype, ffi::TAG_AB)?;
        let wei_md = plain_md(rt, [self.layout.k_pad, self.n], self.dtype, ffi::TAG_ANY)?;
        let dst_md = plain_md(rt, [rows, self.n], ffi::DT_F32, ffi::TAG_AB)?;
        let mut desc = Box::new(ffi::MatmulDesc([0; 4096]));
        let bias_md: *const MemoryDesc = self.bias.as_ref().map_or(std::ptr::null(), |(_, md, _)| &**md);
        // SAFETY: every descriptor pointer is a valid initialised descriptor (or null for no
        // bias) and `desc` is a writable blob larger than `dnnl_matmul_desc_t`.
        let status = unsafe { (api.matmul_desc_init)(&mut *desc, &*src_md, &*wei_md, bias_md, &*dst_md) };
        rt.call("dnnl_matmul_desc_init", status)?;

        let mut attr = std::ptr::null_mut();
        // SAFETY: out-pointer.
        rt.call("dnnl_primitive_attr_create", unsafe { (api.primitive_attr_create)(&mut attr) })?;
        let attr = Handle::new(attr, api.primitive_attr_destroy);
        // SAFETY: `attr` is a live attribute object.
        let status = unsafe { (api.primitive_attr_set_scratchpad_mode)(attr.raw, ffi::SCRATCHPAD_MODE_USER) };
        rt.call("dnnl_primitive_attr_set_scratchpad_mode", status)?;
        if accumulate || self.relu {
            let mut ops = std::ptr::null_mut();
            // SAFETY: out-pointer.
            rt.call("dnnl_post_ops_create", unsafe { (api.post_ops_create)(&mut ops) })?;
            let ops = Handle::new(ops, api.post_ops_destroy);
            if accumulate {
                // SAFETY: `ops` is a live post-ops object.
                rt.call("dnnl_post_ops_append_sum", unsafe { (api.post_ops_append_sum)(ops.raw, 1.0) })?;
            }
            if self.relu {
                // SAFETY: as above; ReLU with slope 0.
                let status = unsafe { (api.post_ops_append_eltwise)(ops.raw, 1.0, ffi::ELTWISE_RELU, 0.0, 0.0) };
                rt.call("dnnl_post_ops_append_eltwise", status)?;
            }
            // SAFETY: both objects are live; the attribute copies the post-ops.
            rt.call("dnnl_primitive_attr_set_post_ops", unsafe {
                (api.primitive_attr_set_post_ops)(attr.raw, ops.raw)
            })?;
        }
        let mut pd = std::ptr::null_mut();
        // SAFETY: `desc` is an initialised matmul descriptor, `attr` a live attribute, the engine
        // lives for the process; no hint.
        let status = unsafe {
            (api.primitive_desc_create)(
                &mut pd,
                (&*desc as *const ffi::MatmulDesc).cast(),
                attr.raw,
                rt.engine,
                std::ptr::null_mut(),
            )
        };
        rt.call("dnnl_primitive_desc_create (matmul)", status)?;
        let pd = Arc::new(Handle::new(pd, api.primitive_desc_destroy));
        // SAFETY: querying a live primitive descriptor; the results point into it.
        let (wei, scratch) = unsafe {
            (
                (api.primitive_desc_query_md)(pd.raw, ffi::QUERY_WEIGHTS_MD, 0),
                (api.primitive_desc_query_md)(pd.raw, ffi::QUERY_SCRATCHPAD_MD, 0),
            )
        };
        if wei.is_null() {
            return Err(Error::Dnnl { call: "dnnl_primitive_desc_query_md (weights)", status: -1 });
        }
        // SAFETY: a null scratchpad descriptor means none is needed; otherwise it is valid.
        let scratchpad_bytes = if scratch.is_null() { 0 } else { unsafe { (api.memory_desc_get_size)(scratch) } };
        let packed = self.packed_for(&pd, wei)?;
        let mut prim = std::ptr::null_mut();
        // SAFETY: out-pointer and a live primitive descriptor.
        rt.call("dnnl_primitive_create", unsafe { (api.primitive_create)(&mut prim, pd.raw) })?;
        let prim = Handle::new(prim, api.primitive_destroy);
        Ok(Prim { pd, prim, packed, src_md, dst_md, scratchpad_bytes })
    }

    /// The weights in the layout `wei` (owned by `pd`): an existing copy or a new reorder.
    fn packed_for(&self, pd: &Arc<Handle>, wei: *const MemoryDesc) -> Result<Arc<Packed>, Error> {
        let rt = self.rt;
        let api = &rt.api;
        let mut packs = self.packs.lock().map_err(|_| Error::BadShape("poisoned weight cache".into()))?;
        for p in packs.iter() {
            // SAFETY: both descriptors are live (owned by live primitive descriptors).
            if unsafe { (api.memory_desc_equal)(p.md, wei) } != 0 {
                return Ok(Arc::clone(p));
            }
        }
        // SAFETY: `wei` is a valid descriptor.
        let bytes = unsafe { (api.memory_desc_get_size)(wei) };
        let mut data = vec![Line([0; 64]); bytes.div_ceil(64).max(1)];
        // SAFETY: `data` has at least the descriptor's size and is kept with the memory object.
        let mem = unsafe { memory(rt, wei, data.as_mut_ptr().cast()) }?;
        let src_md = plain_md(rt, [self.layout.k_pad, self.n], ffi::DT_F32, ffi::TAG_AB)?;
        // SAFETY: `plain` holds the `[k_pad, n]` f32 the descriptor gives; the reorder only
        // reads its source, and the object is dropped at the end of this function.
        let src = unsafe { memory(rt, &*src_md, self.plain.as_ptr() as *mut c_void) }?;
        let mut rpd = std::ptr::null_mut();
        // SAFETY: two valid descriptors on the process's engine, default attributes.
        let status = unsafe {
            (api.reorder_primitive_desc_create)(&mut rpd, &*src_md, rt.engine, wei, rt.engine, std::ptr::null_mut())
        };
        rt.call("dnnl_reorder_primitive_desc_create", status)?;
        let rpd = Handle::new(rpd, api.primitive_desc_destroy);
        let mut reorder = std::ptr::null_mut();
        // SAFETY: out-pointer and a live primitive descriptor.
        rt.call("dnnl_primitive_create (reorder)", unsafe { (api.primitive_create)(&mut reorder, rpd.raw) })?;
        let reorder = Handle::new(reorder, api.primitive_destroy);
        with_local(rt, |local| {
            let args = [
                ffi::ExecArg { arg: ffi::ARG_SRC, memory: src.raw },
                ffi::ExecArg { arg: ffi::ARG_DST, memory: mem.raw },
            ];
            // SAFETY: the reorder reads `plain` (k_pad·n f32, as its descriptor says; oneDNN
            // only reads a source) and writes `data` (sized by the destination descriptor);
            // the CPU stream executes synchronously.
            let status = unsafe { (api.primitive_execute)(reorder.raw, local.stream, 2, args.as_ptr()) };
            rt.call("dnnl_primitive_execute (reorder)", status)
        })?;
        let p = Arc::new(Packed { _pd: Arc::clone(pd), md: wei, _data: data, mem });
        packs.push(Arc::clone(&p));
        Ok(p)
    }

    fn apply(&self, a: &[f32], rows: usize, c: &mut [f32], accumulate: bool) -> Result<(), Error> {
        let prim = self.primitive(rows, accumulate)?;
        let rt = self.rt;
        with_local(rt, |local: &mut Local| {
            let Layout { k, k_pad, .. } = self.layout;
            let src_ptr: *mut c_void = if self.dtype == ffi::DT_BF16 {
                local.src_bf16.resize(rows * k_pad, 0);
                self.layout.convert(a, rows, &mut local.src_bf16);
                local.src_bf16.as_mut_ptr().cast()
            } else if k_pad != k {
                local.src_f32.clear();
                for row in a.chunks_exact(k) {
                    local.src_f32.extend_from_slice(row);
                    local.src_f32.resize(local.src_f32.len() + k_pad - k, 0.0);
                }
                local.src_f32.as_mut_ptr().cast()
            } else {
                // oneDNN only reads its source; the pointer is cast to mutable for the C API.
                a.as_ptr() as *mut c_void
            };
            // SAFETY: `src_ptr` holds `rows·k_pad` values of the source type (built above, or `a`
            // of `rows·k` = `rows·k_pad` f32 checked by `Matmul::apply`), `c` holds `rows·n` f32
            // (checked there); both objects are dropped before this closure returns.
            let src = unsafe { memory(rt, &*prim.src_md, src_ptr) }?;
            // SAFETY: as above.
            let dst = unsafe { memory(rt, &*prim.dst_md, c.as_mut_ptr().cast()) }?;
            let mut args = [ffi::ExecArg { arg: 0, memory: std::ptr::null_mut() }; 5];
            args[0] = ffi::ExecArg { arg: ffi::ARG_SRC, memory: src.raw };
            args[1] = ffi::ExecArg { arg: ffi::ARG_WEIGHTS, memory: prim.packed.mem.raw };
            args[2] = ffi::ExecArg { arg: ffi::ARG_DST, memory: dst.raw };
            let mut count = 3;
            if let Some((_, _, mem)) = &self.bias {
                args[count] = ffi::ExecArg { arg: ffi::ARG_BIAS, memory: mem.raw };
                count += 1;
            }
            let scratch;
            if prim.scratchpad_bytes > 0 {
                let ptr = local.scratchpad(prim.scratchpad_bytes);
                // SAFETY: the primitive descriptor is live; its scratchpad descriptor is valid.
                let md = unsafe { (rt.api.primitive_desc_query_md)(prim.pd.raw, ffi::QUERY_SCRATCHPAD_MD, 0) };
                // SAFETY: `ptr` has at least the scratchpad descriptor's size (this thread's
                // buffer, not reused until the call returns).
                scratch = unsafe { memory(rt, md, ptr) }?;
                args[count] = ffi::ExecArg { arg: ffi::ARG_SCRATCHPAD, memory: scratch.raw };
                count += 1;
            }
            // SAFETY: every memory object wraps a buffer of the size its descriptor gives (source
            // `rows·k_pad` values checked or built above, destination `c` of `rows·n` f32 checked
            // by `Matmul::apply`, packed weights and bias owned by `self`, scratchpad sized from
            // the query); the CPU stream executes synchronously, so the buffers outlive the call.
            let status =
                unsafe { (rt.api.primitive_execute)(prim.prim.raw, local.stream, count as i32, args.as_ptr()) };
            rt.call("dnnl_primitive_execute (matmul)", status)
        })
    }
}

/// Compares a small bf16 product (K not a multiple of 32, split columns, bias, accumulation,
/// ReLU) with the emulation: the two differ only by the order of f32 additions.
pub(crate) fn self_check() -> Result<(), Unavailable> {
    let (m, k, n) = (7, 40, 24);
    let mut state = 0x9E37_79B9_u32;
    let mut next = || {
        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (state >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
    };
    let a: Vec<f32> = (0..m * k).map(|_| next()).collect();
    let w: Vec<f32> = (0..k * n).map(|_| next()).collect();
    let b: Vec<f32> = (0..n).map(|_| next()).collect();
    let start: Vec<f32> = (0..m * n).map(|_| next()).collect();
    let rt = runtime()?;
    let split = Split { columns: 3, weights: true };
    let native_layout = Layout { k, split, k_pad: (k + split.extra()).div_ceil(32) * 32 };
    let native = Onednn::new(rt, ffi::DT_BF16, native_layout, n, &w, Some(&b), true)
        .map_err(|e| Unavailable::Dnnl(e.to_string()))?;
    let emulated = Portable::new(Layout { k, split, k_pad: k + split.extra() }, n, &w, Some(&b), true, true);
    let (mut x, mut y) = (start.clone(), start);
    native.apply(&a, m, &mut x, true).map_err(|e| Unavailable::Dnnl(e.to_string()))?;
    emulated.apply(&a, m, &mut y, true).map_err(|e| Unavailable::Dnnl(e.to_string()))?;
    let scale = y.iter().fold(1e-6f32, |s, v| s.max(v.abs())) as f64;
    let worst = x.iter().zip(&y).map(|(p, q)| ((p - q).abs() as f64) / scale).fold(0.0, f64::max);
    if worst.is_finite() && worst < 1e-4 { Ok(()) } else { Err(Unavailable::SelfCheck { relative_error: worst }) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    fn reference(
        a: &[f32],
        w: &[f32],
        bias: &[f32],
        start: &[f32],
        (m, k, n): (usize, usize, usize),
        acc: bool,
    ) -> Vec<f32> {
        let mut c = if acc { start.to_vec() } else { vec![0.0; m * n] };
        for r in 0..m {
            for j in 0..n {
                let mut s = bias[j] as f64;
                for i in 0..k {
                    s += a[r * k + i] as f64 * w[i * n + j] as f64;
                }
                c[r * n + j] = (c[r * n + j] as f64 + s).max(0.0) as f32;
            }
        }
        c
    }

    #[test]
    fn emulation_is_the_product_of_rounded_values() -> Result<(), Error> {
        let (m, k, n) = (5, 37, 19);
        let (a, w, b, start) = (data(m * k, 1), data(k * n, 2), data(n, 3), data(m * n, 4));
        let mm = Matmul::new(Kernel::EmulatedBf16, (k, n), &w, Some(&b), true)?;
        let mut c = start.clone();
        mm.apply(&a, m, &mut c, true)?;
        let ar: Vec<f32> = a.iter().map(|&v| bf16::round(v)).collect();
        let wr: Vec<f32> = w.iter().map(|&v| bf16::round(v)).collect();
        let want = reference(&ar, &wr, &b, &start, (m, k, n), true);
        for (x, y) in c.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        Ok(())
    }

    #[test]
    fn bad_lengths_are_errors() -> Result<(), Error> {
        assert!(Matmul::new(Kernel::EmulatedBf16, (2, 2), &[0.0; 3], None, false).is_err());
        assert!(Matmul::new(Kernel::EmulatedBf16, (0, 2), &[], None, false).is_err());
        let mm = Matmul::new(Kernel::EmulatedBf16, (2, 2), &[0.0; 4], None, false)?;
        assert!(mm.apply(&[0.0; 3], 2, &mut [0.0; 4], false).is_err());
        assert!(mm.apply(&[0.0; 4], 2, &mut [0.0; 3], false).is_err());
        Ok(())
    }

    /// oneDNN's f32 kernel (available on any x86-64 CPU once the library loads) against an
    /// f64 reference, over shapes that exercise every primitive option.
    #[test]
    fn onednn_f32_matches_f64_reference() -> Result<(), Error> {
        if crate::test_policy::library_missing_is_ok() {
            return Ok(());
        }
        for &(m, k, n, acc, with_bias) in &[
            (1, 5, 3, false, false),
            (7, 40, 24, true, true),
            (100, 172, 512, false, true),
            (33, 128, 512, true, false),
        ] {
            let (a, w, b, start) = (data(m * k, 5), data(k * n, 6), data(n, 7), data(m * n, 8));
            let zero = vec![0.0; n];
            let mm = Matmul::new(Kernel::OnednnF32, (k, n), &w, with_bias.then_some(&b[..]), true)?;
            let mut c = start.clone();
            mm.apply(&a, m, &mut c, acc)?;
            let want = reference(&a, &w, if with_bias { &b } else { &zero }, &start, (m, k, n), acc);
            for (x, y) in c.iter().zip(&want) {
                assert!((x - y).abs() < 1e-4 * (1.0 + y.abs()), "{m}x{k}x{n}: {x} vs {y}");
            }
        }
        Ok(())
    }

    /// One `Matmul` serves several threads at once (each with its own stream and scratchpad),
    /// with row counts that create primitives concurrently.
    #[test]
    fn onednn_f32_is_shared_by_threads() -> Result<(), Error> {
        if crate::test_policy::library_missing_is_ok() {
            return Ok(());
        }
        let (k, n) = (172, 512);
        let (w, b) = (data(k * n, 13), data(n, 14));
        let mm = Matmul::new(Kernel::OnednnF32, (k, n), &w, Some(&b), false)?;
        let reference = Matmul::new(Kernel::GemmF32, (k, n), &w, Some(&b), false)?;
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..4)
                .map(|t| {
                    let (mm, reference) = (&mm, &reference);
                    scope.spawn(move || -> Result<(), Error> {
                        for round in 0..20 {
                            let m = 1 + (t * 37 + round * 11) % 120;
                            let a = data(m * k, (t * 100 + round) as u64);
                            let (mut x, mut y) = (vec![0.0; m * n], vec![0.0; m * n]);
                            mm.apply(&a, m, &mut x, false)?;
                            reference.apply(&a, m, &mut y, false)?;
                            for (p, q) in x.iter().zip(&y) {
                                assert!((p - q).abs() < 1e-4 * (1.0 + q.abs()), "thread {t}, {m} rows: {p} vs {q}");
                            }
                        }
                        Ok(())
                    })
                })
                .collect();
            handles.into_iter().try_for_each(|h| h.join().unwrap_or_else(|_| panic!("a thread panicked")))
        })
    }

    /// Where the native bf16 path runs, it agrees with the emulation to f32 rounding.
    #[test]
    fn onednn_bf16_matches_emulation_where_available() -> Result<(), Error> {
        if crate::test_policy::bf16_missing_is_ok() {
            return Ok(());
        }
        for &(m, k, n, acc) in
            &[(1, 5, 3, false), (100, 172, 512, false), (100, 128, 512, true), (1000, 150, 512, false)]
        {
            let (a, w, b, start) = (data(m * k, 9), data(k * n, 10), data(n, 11), data(m * n, 12));
            let native = Matmul::new(Kernel::OnednnBf16, (k, n), &w, Some(&b), false)?;
            let emulated = Matmul::new(Kernel::EmulatedBf16, (k, n), &w, Some(&b), false)?;
            let (mut x, mut y) = (start.clone(), start);
            native.apply(&a, m, &mut x, acc)?;
            emulated.apply(&a, m, &mut y, acc)?;
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() < 1e-4 * (1.0 + q.abs()), "{m}x{k}x{n}: {p} vs {q}");
            }
        }
        Ok(())
    }
}
