//! The crate boundaries ARCHITECTURE.md states, checked on what each library crate really links: `cargo tree`'s
//! normal dependencies, with the features the build resolves (cargo metadata's graph also lists optional
//! dependencies no feature turns on), through any chain.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

/// The names of every package `package` links: its normal dependencies, theirs, and so on.
fn linked(workspace: &Path, package: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned());
    let output = Command::new(cargo)
        .args(["tree", "--locked", "--offline", "-e", "normal", "--prefix", "none", "--format", "{p}", "-p", package])
        .arg("--manifest-path")
        .arg(workspace.join("Cargo.toml"))
        .output()
        .expect("cargo tree runs");
    assert!(output.status.success(), "cargo tree -p {package}: {}", String::from_utf8_lossy(&output.stderr));
    let text = String::from_utf8(output.stdout).expect("cargo tree prints text");
    let mut names: BTreeSet<String> =
        text.lines().filter_map(|line| line.split_whitespace().next()).map(str::to_owned).collect();
    assert!(names.remove(package), "cargo tree -p {package} starts with {package}: {text}");
    names
}

#[test]
fn every_arrow_points_down_no_library_links_what_its_invariant_rules_out() {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace");
    let rules: [(&str, &[&str]); 5] = [
        // The problem itself: no process, network or file format of a run.
        ("vsn-common", &["tonic", "prost", "tokio", "hyper", "rustls", "vsn-proto", "vsn-artifacts", "vsn-runtime"]),
        // The files of a run: readable offline, by the Python package.
        ("vsn-artifacts", &["tonic", "tokio", "hyper", "rustls", "vsn-proto", "vsn-runtime", "vsn-learner"]),
        // The wire: no process plumbing, no run files.
        ("vsn-proto", &["clap", "metrics-exporter-prometheus", "tracing-subscriber", "vsn-artifacts", "vsn-runtime"]),
        // The Python wheel: the simulator, policies and run files, no server or client.
        ("vsn-python", &["tonic", "tokio", "hyper", "rustls", "vsn-proto", "vsn-runtime", "vsn-learner", "vsn-actor"]),
        // Actors never link the learner.
        ("vsn-actor", &["vsn-learner", "vsn-artifacts"]),
    ];
    let mut broken = Vec::new();
    for (package, forbidden) in rules {
        let links = linked(workspace, package);
        broken
            .extend(forbidden.iter().filter(|name| links.contains(**name)).map(|name| format!("{package} -> {name}")));
    }
    assert!(broken.is_empty(), "dependencies ARCHITECTURE.md rules out: {broken:?}");
    // The check sees real edges: the learner links all of them.
    let learner = linked(workspace, "vsn-learner");
    for expected in ["vsn-common", "vsn-artifacts", "vsn-proto", "vsn-runtime", "tonic", "tokio"] {
        assert!(learner.contains(expected), "vsn-learner links {expected}");
    }
}

/// The `use super::…` lines of a file's code outside its tests, each as the path after `super::`.
fn imports_from_parent(text: &str) -> Vec<String> {
    let code = text.split("#[cfg(test)]").next().unwrap_or_default();
    code.lines().filter_map(|line| line.trim().strip_prefix("use super::")).map(str::to_owned).collect()
}

#[test]
fn inside_the_learners_server_every_arrow_points_down() {
    // Each child of `server/` imports from a sibling module (`super::aggregate::…`), never an item of
    // `server/mod.rs` itself (`super::*`, `super::stopped`), which is the top that sets the children up.
    let server = Path::new(env!("CARGO_MANIFEST_DIR")).join("../learner/src/server");
    let modules: BTreeSet<String> = std::fs::read_dir(&server)
        .expect("learner/src/server")
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.file_name().is_some_and(|name| name != "mod.rs"))
        .map(|path| path.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    assert!(modules.contains("writer") && modules.contains("apply"), "{modules:?}");
    let mut upward = Vec::new();
    for module in &modules {
        let path = server.join(format!("{module}.rs"));
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        for import in imports_from_parent(&text) {
            let first = import.split([':', ';', '{', ' ']).next().unwrap_or_default();
            let sibling = modules.contains(first) || first == "super";
            if !sibling {
                upward.push(format!("{module}.rs: use super::{import}"));
            }
        }
    }
    assert!(upward.is_empty(), "imports from server/mod.rs: {upward:#?}");
    // The writer reports through a type of its own: it imports nothing of the apply thread, which owns it.
    let writer = std::fs::read_to_string(server.join("writer.rs")).unwrap();
    assert!(!imports_from_parent(&writer).iter().any(|import| import.starts_with("apply")), "writer imports apply");
}
