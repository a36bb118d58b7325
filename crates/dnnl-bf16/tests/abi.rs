//! The opaque descriptor blobs of `ffi` are large enough, and the constants this crate hard-codes
//! equal the installed header's: a C program compiled against `dnnl.h` (Debian's libdnnl-dev)
//! prints both. Needs a C compiler and the header (Debian's libdnnl-dev); their absence fails
//! only where the native path is required (`dnnl_bf16::test_policy::native_required`: a CPU with
//! bf16 under `GANTRACK_REQUIRE_TOOLS=1`, or `GANTRACK_REQUIRE_BF16=1`).

use std::path::Path;
use std::process::Command;

const HEADER: &str = "/usr/include/oneapi/dnnl/dnnl.h";

const PROGRAM: &str = r#"
#include <oneapi/dnnl/dnnl.h>
#include <stdio.h>
#define P(x) printf("%s %lld\n", #x, (long long)(x));
int main(void) {
    P(sizeof(dnnl_memory_desc_t)) P(_Alignof(dnnl_memory_desc_t)) P(sizeof(dnnl_matmul_desc_t))
    P(sizeof(dnnl_exec_arg_t)) P(sizeof(dnnl_dims_t))
    P(dnnl_success) P(dnnl_bf16) P(dnnl_f32) P(dnnl_format_tag_any) P(dnnl_ab) P(dnnl_cpu)
    P(dnnl_stream_default_flags) P(dnnl_query_impl_info_str) P(dnnl_query_weights_md)
    P(dnnl_query_scratchpad_md) P(dnnl_scratchpad_mode_user) P(dnnl_eltwise_relu)
    P(DNNL_ARG_SRC) P(DNNL_ARG_DST) P(DNNL_ARG_WEIGHTS) P(DNNL_ARG_BIAS) P(DNNL_ARG_SCRATCHPAD)
    P(dnnl_cpu_isa_avx512_core_bf16) P(dnnl_cpu_isa_avx512_core_amx)
    return 0;
}
"#;

#[test]
fn descriptor_sizes_and_constants_match_the_header() {
    let required = dnnl_bf16::test_policy::native_required();
    if !Path::new(HEADER).exists() {
        assert!(!required, "{HEADER} is required here (apt-get install libdnnl-dev)");
        eprintln!("NOT CHECKED: {HEADER} missing (apt-get install libdnnl-dev)");
        return;
    }
    let dir = std::env::temp_dir().join(format!("dnnl-bf16-abi-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let (source, binary) = (dir.join("abi.c"), dir.join("abi"));
    std::fs::write(&source, PROGRAM).expect("write C source");
    let compiled = Command::new("cc").arg(&source).arg("-o").arg(&binary).status();
    match compiled {
        Ok(s) if s.success() => {}
        other => {
            assert!(!required, "compiling the ABI probe failed: {other:?}");
            eprintln!("NOT CHECKED: no C compiler ({other:?})");
            return;
        }
    }
    let out = Command::new(&binary).output().expect("run the ABI probe");
    let _ = std::fs::remove_dir_all(&dir);
    let text = String::from_utf8_lossy(&out.stdout);
    let value = |name: &str| -> i64 {
        text.lines()
            .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')).and_then(|v| v.parse().ok()))
            .unwrap_or_else(|| panic!("{name} missing in {text}"))
    };
    use dnnl_bf16::ffi;
    assert!(value("sizeof(dnnl_memory_desc_t)") as usize <= std::mem::size_of::<ffi::MemoryDesc>());
    assert!(value("_Alignof(dnnl_memory_desc_t)") as usize <= std::mem::align_of::<ffi::MemoryDesc>());
    assert!(value("sizeof(dnnl_matmul_desc_t)") as usize <= std::mem::size_of::<ffi::MatmulDesc>());
    assert_eq!(value("sizeof(dnnl_exec_arg_t)") as usize, std::mem::size_of::<ffi::ExecArg>());
    assert_eq!(value("sizeof(dnnl_dims_t)") as usize, std::mem::size_of::<ffi::Dims>());
    let constants: [(&str, i64); 19] = [
        ("dnnl_success", ffi::SUCCESS as i64),
        ("dnnl_bf16", ffi::DT_BF16 as i64),
        ("dnnl_f32", ffi::DT_F32 as i64),
        ("dnnl_format_tag_any", ffi::TAG_ANY as i64),
        ("dnnl_ab", ffi::TAG_AB as i64),
        ("dnnl_cpu", ffi::ENGINE_CPU as i64),
        ("dnnl_stream_default_flags", ffi::STREAM_DEFAULT_FLAGS as i64),
        ("dnnl_query_impl_info_str", ffi::QUERY_IMPL_INFO_STR as i64),
        ("dnnl_query_weights_md", ffi::QUERY_WEIGHTS_MD as i64),
        ("dnnl_query_scratchpad_md", ffi::QUERY_SCRATCHPAD_MD as i64),
        ("dnnl_scratchpad_mode_user", ffi::SCRATCHPAD_MODE_USER as i64),
        ("dnnl_eltwise_relu", ffi::ELTWISE_RELU as i64),
        ("DNNL_ARG_SRC", ffi::ARG_SRC as i64),
        ("DNNL_ARG_DST", ffi::ARG_DST as i64),
        ("DNNL_ARG_WEIGHTS", ffi::ARG_WEIGHTS as i64),
        ("DNNL_ARG_BIAS", ffi::ARG_BIAS as i64),
        ("DNNL_ARG_SCRATCHPAD", ffi::ARG_SCRATCHPAD as i64),
        ("dnnl_cpu_isa_avx512_core_bf16", ffi::ISA_AVX512_CORE_BF16 as i64),
        ("dnnl_cpu_isa_avx512_core_amx", ffi::ISA_AVX512_CORE_AMX as i64),
    ];
    for (name, ours) in constants {
        assert_eq!(value(name), ours, "{name}");
    }
}
