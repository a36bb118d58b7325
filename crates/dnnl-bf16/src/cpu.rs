//! What the CPU and the OS offer for bf16.

use std::fmt;

/// The instruction-set facts that decide whether native bf16 can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuFeatures {
    /// AVX2 and FMA (the f32 kernels' baseline).
    pub avx2_fma: bool,
    /// AVX-512 foundation.
    pub avx512f: bool,
    /// AVX-512-BF16 (`vdpbf16ps`), enabled by the OS.
    pub avx512_bf16: bool,
    /// AMX-BF16 and AMX-TILE in CPUID, and the tile state enabled in XCR0 by the OS.
    pub amx_bf16: bool,
}

impl CpuFeatures {
    /// Reads CPUID/XCR0 (once per call; cheap).
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            Self {
                avx2_fma: std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
                avx512f: std::arch::is_x86_feature_detected!("avx512f"),
                avx512_bf16: std::arch::is_x86_feature_detected!("avx512bf16"),
                amx_bf16: amx_bf16(),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Self::default()
        }
    }

    /// Whether either native bf16 dot-product instruction set is there.
    pub fn has_native_bf16(&self) -> bool {
        self.avx512_bf16 || self.amx_bf16
    }
}

impl fmt::Display for CpuFeatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "avx2+fma {}, avx512f {}, avx512_bf16 {}, amx_bf16 {}",
            self.avx2_fma, self.avx512f, self.avx512_bf16, self.amx_bf16
        )
    }
}

/// AMX-BF16 as CPUID leaf 7 reports it (EDX bits 22 and 24), with the OS having enabled the
/// tile configuration and data state (XCR0 bits 17 and 18). Rust's own detection of
/// `amx-bf16` is not stable yet. (Linux additionally grants tile data per process through
/// `arch_prctl(ARCH_REQ_XCOMP_PERM)`, which oneDNN requests itself before its first tile use.)
#[cfg(target_arch = "x86_64")]
fn amx_bf16() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    let max_leaf = __cpuid(0).eax;
    if max_leaf < 7 {
        return false;
    }
    let leaf7 = __cpuid_count(7, 0);
    let cpu = leaf7.edx & (1 << 22) != 0 && leaf7.edx & (1 << 24) != 0;
    let osxsave = __cpuid(1).ecx & (1 << 27) != 0;
    if !cpu || !osxsave {
        return false;
    }
    // SAFETY: XGETBV is available because CPUID reports OSXSAVE (checked just above); reading
    // XCR0 has no side effects.
    let xcr0 = unsafe { std::arch::x86_64::_xgetbv(0) };
    xcr0 & (0b11 << 17) == 0b11 << 17
}
