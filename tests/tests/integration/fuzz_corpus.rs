//! The committed fuzz corpus (`fuzz/corpus/TARGET/`: inputs cargo fuzz found interesting, and every input that
//! once broke an invariant) through the fuzz targets' bodies, on the stable toolchain: a regression of the
//! decoders or validators shows here without a fuzzing run.

use std::path::PathBuf;

use vsn_tests::fuzz::{TARGETS, seeds};

fn corpus_dir(target: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus").join(target)
}

#[test]
fn every_committed_fuzz_input_goes_through_its_target_without_breaking_an_invariant() {
    for (name, target) in TARGETS {
        let dir = corpus_dir(name);
        let inputs: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("no corpus for fuzz target {name} at {}: {e}", dir.display()))
            .map(|entry| entry.unwrap().path())
            .collect();
        assert!(inputs.len() >= 2, "the corpus of {name} at {} is (nearly) empty", dir.display());
        for input in inputs {
            let bytes = std::fs::read(&input).unwrap();
            if std::panic::catch_unwind(|| target(&bytes)).is_err() {
                panic!("fuzz target {name} broke on {}", input.display());
            }
        }
    }
}

#[test]
fn the_seed_inputs_get_through_every_check_to_the_invariants() {
    // Seeds that a target refuses on the way would make a poor start for its corpus. The checkpoint seed is a
    // header without its megabytes of tensors: refused, by design.
    for (name, bytes) in seeds() {
        let target = TARGETS.iter().find(|(n, _)| *n == name).unwrap().1;
        assert_eq!(target(&bytes), name != "checkpoint", "seed of {name}: {bytes:?}");
    }
}
