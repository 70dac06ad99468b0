//! Writes the fuzz targets' seed inputs (`vsn_tests::fuzz::seeds`) into `fuzz/corpus/TARGET/seed-N`, the start
//! of a corpus for `cargo +nightly fuzz run TARGET`. Existing files are kept.
//!
//! `cargo run --release -p vsn-tests --example fuzz_seeds`

use std::collections::BTreeMap;
use std::path::PathBuf;

fn main() -> std::io::Result<()> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for (target, bytes) in vsn_tests::fuzz::seeds() {
        let n = counts.entry(target).or_default();
        let dir = root.join(target);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(format!("seed-{n}")), bytes)?;
        *n += 1;
    }
    for (target, n) in counts {
        println!("{target}: {n} seeds in {}", root.join(target).display());
    }
    Ok(())
}
