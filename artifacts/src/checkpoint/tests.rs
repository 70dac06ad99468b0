use super::*;

fn sample(version: u64) -> Checkpoint {
    let params: Vec<f32> = (0..PARAMETER_COUNT).map(|i| (i as f32 * 0.001).sin()).collect();
    let mut optimizer = OptimizerState::new(OptimizerKind::Rmsprop, PARAMETER_COUNT);
    if let OptimizerState::Rmsprop { square_avg } = &mut optimizer {
        square_avg[7] = 0.5;
    }
    Checkpoint { version, updates: version * 2, schedule: (version * 2) as f64, params, optimizer }
}

#[test]
fn fresh_moves_an_earlier_runs_checkpoints_aside_so_pruning_keeps_the_new_ones() {
    let dir = tempfile::tempdir().unwrap();
    for version in [500, 1000, 1500] {
        save(dir.path(), &sample(version), 3).unwrap();
    }
    let fresh = resume(dir.path(), true, 0, OptimizerKind::Rmsprop).unwrap();
    assert_eq!(fresh.version, 0);
    assert!(list(dir.path()).unwrap().is_empty(), "the earlier run's checkpoints are out of the way");
    let aside = list(&dir.path().join("previous-1")).unwrap();
    assert_eq!(aside.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [1500, 1000, 500], "nothing deleted");
    // The new run's checkpoints are kept by pruning, and a resume finds the newest of them.
    for version in [10, 20, 30, 40] {
        save(dir.path(), &sample(version), 3).unwrap();
    }
    assert_eq!(list(dir.path()).unwrap().iter().map(|(v, _)| *v).collect::<Vec<_>>(), [40, 30, 20]);
    assert_eq!(resume(dir.path(), false, 0, OptimizerKind::Rmsprop).unwrap().version, 40);
    // A second fresh start takes the next folder.
    resume(dir.path(), true, 0, OptimizerKind::Rmsprop).unwrap();
    assert_eq!(list(&dir.path().join("previous-2")).unwrap().len(), 3);
    assert_eq!(list(&dir.path().join("previous-1")).unwrap().len(), 3);
}

#[test]
fn the_same_checkpoint_encodes_to_the_same_bytes_and_decodes_back() {
    // Seven metadata keys in a `HashMap`: without the sorted header, two encodings almost never agree.
    let checkpoint = sample(12);
    let first = encode(&checkpoint);
    for _ in 0..8 {
        assert!(encode(&checkpoint) == first, "an encoding differs from the first");
    }
    assert_eq!(decode(&first, Path::new("mem")).unwrap(), checkpoint);
}

#[test]
fn an_adascale_schedule_round_trips_and_a_bad_one_is_refused_naming_it() {
    // Under AdaScale the schedule lags the gradients used; it must come back exactly (a resumed run anneals from
    // where it was), and files of every other rule carry no key for it.
    let checkpoint = Checkpoint { schedule: 7.123_456_789_012_345, ..sample(12) };
    assert_eq!(decode(&encode(&checkpoint), Path::new("mem")).unwrap(), checkpoint);
    let plain = encode(&sample(12));
    assert!(!String::from_utf8_lossy(&plain[..200]).contains("schedule"), "no key where it equals the updates");
    assert_eq!(decode(&plain, Path::new("mem")).unwrap().schedule, 24.0, "absent: the gradients used");
    for bad in [f64::NAN, -1.0, f64::INFINITY] {
        let error = decode(&encode(&Checkpoint { schedule: bad, ..sample(12) }), Path::new("mem")).unwrap_err();
        assert!(error.to_string().contains("\"schedule\""), "{error}");
    }
}

#[test]
fn round_trip_and_newest_first() {
    let dir = tempfile::tempdir().unwrap();
    for version in [3, 10, 7] {
        save(dir.path(), &sample(version), 2).unwrap();
    }
    let listed: Vec<u64> = list(dir.path()).unwrap().into_iter().map(|(v, _)| v).collect();
    assert_eq!(listed, vec![10, 7], "keeps the newest two");
    let NewestValid { found, refused } = load_newest_valid(dir.path()).unwrap();
    assert!(refused.is_empty());
    assert_eq!(found.unwrap().1, sample(10));
}

#[test]
fn corrupt_and_truncated_files_are_refused_and_skipped() {
    let dir = tempfile::tempdir().unwrap();
    save(dir.path(), &sample(1), 5).unwrap();
    let flipped = save(dir.path(), &sample(2), 5).unwrap();
    let truncated = save(dir.path(), &sample(3), 5).unwrap();
    let mut bytes = fs::read(&flipped).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    fs::write(&flipped, bytes).unwrap();
    let bytes = fs::read(&truncated).unwrap();
    fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();

    let NewestValid { found, refused } = load_newest_valid(dir.path()).unwrap();
    assert_eq!(found.unwrap().1.version, 1);
    let messages: Vec<String> = refused.iter().map(ToString::to_string).collect();
    assert_eq!(messages.len(), 2, "{messages:?}");
    assert!(messages[0].contains("not a readable safetensors file"), "{messages:?}");
    assert!(messages[1].contains("checksum mismatch"), "{messages:?}");
}

#[test]
fn an_average_is_the_mean_of_the_newest_readable_checkpoints_and_never_of_fewer() {
    let dir = tempfile::tempdir().unwrap();
    let with = |version: u64, offset: f32| Checkpoint {
        params: sample(version).params.iter().map(|p| p + offset).collect(),
        ..sample(version)
    };
    save(dir.path(), &with(100, 3.0), 10).unwrap();
    save(dir.path(), &with(200, 1.0), 10).unwrap();
    let torn = save(dir.path(), &with(300, 50.0), 10).unwrap();
    save(dir.path(), &with(400, -1.0), 10).unwrap();
    let bytes = fs::read(&torn).unwrap();
    fs::write(&torn, &bytes[..bytes.len() / 2]).unwrap();

    let base = sample(0).params;
    // The newest three readable: 400, 200 and 100 (300 is torn and skipped), offsets −1, 1 and 3: a mean of 1.
    let (weights, versions) = load_averaged_weights(dir.path(), 3).unwrap();
    assert_eq!(versions, [400, 200, 100]);
    for (w, b) in weights.iter().zip(&base) {
        assert!((w - (b + 1.0)).abs() < 1e-6, "{w} against {}", b + 1.0);
    }
    let (newest, versions) = load_averaged_weights(dir.path(), 1).unwrap();
    assert_eq!((newest, versions), (load_weights(dir.path()).unwrap(), vec![400]));

    let error = load_averaged_weights(dir.path(), 4).unwrap_err().to_string();
    assert!(error.contains("newest 4 checkpoints needs 4 readable ones, it holds 3"), "{error}");
    let error = load_averaged_weights(dir.path(), 0).unwrap_err().to_string();
    assert!(error.contains("it holds 0"), "{error}");
    let file = dir.path().join("checkpoint-000000000400.safetensors");
    assert_eq!(load_averaged_weights(&file, 1).unwrap().1, [400]);
    let error = load_averaged_weights(&file, 2).unwrap_err().to_string();
    assert!(error.contains("needs a run dir or a checkpoint folder, not a file"), "{error}");
}
