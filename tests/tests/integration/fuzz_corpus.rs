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
        let mut through = 0;
        for input in &inputs {
            let bytes = std::fs::read(input).unwrap();
            match std::panic::catch_unwind(|| target(&bytes)) {
                Ok(passed) => through += usize::from(passed),
                Err(_) => panic!("fuzz target {name} broke on {}", input.display()),
            }
        }
        // A corpus whose every input is refused on the way never exercises the target's invariants.
        assert!(through >= 2, "only {through} of {} inputs of {name} get through to the invariants", inputs.len());
    }
}

#[test]
fn the_seed_inputs_get_through_every_check_to_the_invariants() {
    // Seeds that a target refuses on the way would make a poor start for its corpus.
    for (name, bytes) in seeds() {
        let target = TARGETS.iter().find(|(n, _)| *n == name).unwrap().1;
        assert!(target(&bytes), "seed of {name}: {bytes:?}");
    }
}
