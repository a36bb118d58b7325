//! The crate graph is the architecture (ARCHITECTURE.md): these tests read it
//! from cargo and fail when a crate gains a dependency its layer must not
//! have, so the layering is checked on every `cargo test`, not by convention.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

fn cargo(args: &[&str]) -> String {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out =
        Command::new(cargo).args(args).current_dir(Path::new(env!("CARGO_MANIFEST_DIR"))).output().expect("cargo runs");
    assert!(out.status.success(), "cargo {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("utf-8")
}

/// The package names in `package`'s normal (non-dev, non-build) dependency tree.
fn normal_tree(package: &str) -> BTreeSet<String> {
    cargo(&["tree", "--offline", "-p", package, "-e", "normal", "--prefix", "none", "--no-dedupe"])
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_string)
        .collect()
}

/// What the service binary links never includes the training stack, the
/// studies' rendering and progress bars, or the highway and pedestrian data readers.
#[test]
fn the_service_links_no_training_study_or_data_pipeline_crate() {
    let tree = normal_tree("gantrack");
    for forbidden in [
        "candle-core",
        "candle-nn",
        "plotters",
        "indicatif",
        "csv",
        "roxmltree",
        "gantrack-learn",
        "gantrack-highway",
        "gantrack-pedestrian",
        "gantrack-studies",
    ] {
        assert!(!tree.contains(forbidden), "gantrack-serve's dependency tree contains {forbidden}");
    }
    assert!(tree.contains("gantrack-core") && tree.contains("gantrack-infer"));
}

/// Each workspace crate depends (normally) on the workspace crates below it
/// only: core and dnnl-bf16 on none; infer, highway and pedestrian on core (infer also on dnnl-bf16); learn on core and infer;
/// studies on everything but the service; the service on core and infer.
#[test]
fn no_crate_depends_on_a_layer_above_it() {
    let metadata: serde_json::Value =
        serde_json::from_str(&cargo(&["metadata", "--offline", "--format-version", "1", "--no-deps"]))
            .expect("cargo metadata is JSON");
    let allowed: BTreeMap<&str, &[&str]> = BTreeMap::from([
        ("gantrack-core", &[][..]),
        // oneDNN by dlopen, the bf16 emulation and the vectorised normals: knows no gantrack crate.
        ("dnnl-bf16", &[][..]),
        ("gantrack-infer", &["gantrack-core"][..]),
        ("gantrack-highway", &["gantrack-core"][..]),
        ("gantrack-pedestrian", &["gantrack-core"][..]),
        ("gantrack-learn", &["gantrack-core", "gantrack-infer"][..]),
        (
            "gantrack-studies",
            &["gantrack-core", "gantrack-infer", "gantrack-learn", "gantrack-highway", "gantrack-pedestrian"][..],
        ),
        ("gantrack", &["gantrack-core", "gantrack-infer"][..]),
    ]);
    let packages = metadata["packages"].as_array().expect("packages");
    let mut seen = BTreeSet::new();
    for package in packages {
        let name = package["name"].as_str().expect("name");
        let Some(allowed) = allowed.get(name) else {
            panic!("workspace crate {name} is not in this test's (and ARCHITECTURE.md's) crate graph");
        };
        seen.insert(name);
        for dep in package["dependencies"].as_array().expect("dependencies") {
            let dep_name = dep["name"].as_str().expect("dependency name");
            let normal = dep["kind"].is_null();
            if normal && dep_name.starts_with("gantrack") {
                assert!(allowed.contains(&dep_name), "{name} depends on {dep_name}, a layer it must not know");
            }
        }
    }
    assert_eq!(seen.len(), allowed.len(), "every crate of the graph is a workspace member");
}
