//! Fuzzing, bounded: property tests that feed arbitrary and mutated input to the tracks
//! readers and the weights loader. Errors are fine; a panic, or a result that is not what the
//! readers document, is a failure. Case counts keep the whole file to a few seconds of
//! `cargo test`; `PROPTEST_CASES=100000 cargo test -p visionnet-suite --test fuzz` runs longer.

use std::io::BufReader;

use proptest::prelude::*;
use visionnet_core::data::{
    observation, read_frames, read_tracks, windows, FrameSpan, TrackRows, Tracks,
};
use visionnet_core::model::VisionNet;
use visionnet_core::weights::WeightStore;

const SHIPPED: &[u8] = include_bytes!("../weights/visionnet-compact.safetensors");

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(cases),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Everything a caller may do with tracks, none of which may panic.
fn exercise(tracks: &Tracks) {
    assert!(tracks.frames.windows(2).all(|w| w[0] < w[1]));
    assert!(tracks.frame_step > 0 || tracks.frames.len() < 2);
    for p in &tracks.points {
        assert!(p.x.is_finite() && p.y.is_finite());
        assert!(p.x.abs() <= 1e7 && p.y.abs() <= 1e7);
    }
    for t_obs in [1, 2, 8] {
        if let Ok(obs) = observation(tracks, t_obs, None, 0.5) {
            assert_eq!(obs.frames.len(), t_obs);
            assert!(obs.agents.iter().all(|a| a.positions.len() == t_obs));
        }
        if let Some(&f) = tracks.frames.first() {
            let _ = observation(tracks, t_obs, Some(f), 0.5);
        }
    }
    let _ = windows(tracks, 3, 1, 0.5);
}

/// The whole-file reader and the streaming collector agree: same success, and the collector
/// keeps exactly the last `before` frames of the whole file.
fn readers_agree(bytes: &[u8]) {
    let whole = read_tracks(bytes, "f");
    let all = read_frames(
        BufReader::new(bytes),
        "f",
        FrameSpan {
            before: usize::MAX,
            after: 0,
            at: None,
        },
    );
    assert_eq!(whole.is_ok(), all.is_ok(), "{whole:?} vs {all:?}");
    // Rows are yielded up to the first error, never past it.
    let rows: Vec<_> = TrackRows::new(bytes, "f").collect();
    assert!(rows.iter().rev().skip(1).all(|r| r.is_ok()));
    if let Ok(t) = &whole {
        exercise(t);
        assert_eq!(all.unwrap().0.points, t.points);
        for before in [1, 3] {
            let (kept, stats) = read_frames(
                bytes,
                "f",
                FrameSpan {
                    before,
                    after: 0,
                    at: None,
                },
            )
            .unwrap();
            let n = t.frames.len();
            assert_eq!(kept.frames, t.frames[n.saturating_sub(before)..]);
            assert_eq!(stats.rows_read, t.points.len());
            exercise(&kept);
        }
        let at = t.frames[t.frames.len() / 2];
        let (kept, _) = read_frames(
            bytes,
            "f",
            FrameSpan {
                before: 2,
                after: 2,
                at: Some(at),
            },
        )
        .unwrap();
        let k = t.frame_index(at).unwrap();
        assert_eq!(
            kept.frames,
            t.frames[k.saturating_sub(1)..(k + 3).min(t.frames.len())]
        );
    }
}

/// A plausible tracks line: numbers, separators and the words the reader knows, in any mix.
fn tracks_line() -> impl Strategy<Value = String> {
    let token = prop_oneof![
        4 => (-30i64..30).prop_map(|v| v.to_string()),
        2 => any::<f64>().prop_map(|v| v.to_string()),
        2 => (-1e8f64..1e8).prop_map(|v| format!("{v:.3}")),
        1 => prop::sample::select(vec![
            "frame", "agent_id", "x", "y", "width", "type", "NaN", "inf", "-inf", "1e30",
            "780.0", "#", "", "\"3\"", "car", "1e16", "0x10", "\u{feff}", "é",
        ])
        .prop_map(String::from),
    ];
    let sep = prop::sample::select(vec![",", " ", "\t", ", ", ",,"]);
    prop::collection::vec((token, sep), 0..7).prop_map(|parts| {
        let mut line = String::new();
        for (t, s) in parts {
            line += &t;
            line += s;
        }
        line.pop();
        line
    })
}

/// A valid file of `frame agent x y` rows in random order, sometimes with a duplicate.
fn valid_rows() -> impl Strategy<Value = String> {
    (
        prop::collection::btree_set((0i64..40, 0i64..6), 1..80),
        any::<bool>(),
        prop::collection::vec(-100.0f64..100.0, 160),
        any::<prop::sample::Index>(),
    )
        .prop_flat_map(|(keys, csv, coords, dup)| {
            let mut rows: Vec<String> = keys
                .iter()
                .enumerate()
                .map(|(i, &(f, a))| {
                    let (x, y) = (coords[2 * i % 160], coords[(2 * i + 1) % 160]);
                    if csv {
                        format!("{},{a},{x},{y}", f * 10)
                    } else {
                        format!("{}\t{a}\t{x}\t{y}", f * 10)
                    }
                })
                .collect();
            let with_dup = dup.index(4) == 0;
            if with_dup {
                let copy = rows[dup.index(rows.len())].clone();
                rows.push(copy);
            }
            (Just(csv), Just(rows).prop_shuffle(), Just(with_dup))
        })
        .prop_map(|(csv, rows, _)| {
            let mut text = if csv {
                "frame,agent_id,x,y\n".to_string()
            } else {
                String::new()
            };
            text += &rows.join("\n");
            text
        })
}

proptest! {
    #![proptest_config(config(512))]

    #[test]
    fn tracks_from_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
        readers_agree(&bytes);
    }

    #[test]
    fn tracks_from_plausible_lines(
        header in prop::option::of(prop::sample::select(vec![
            "frame,agent_id,x,y", "y,x,frame,agent_id,width,type", "frame,agent_id,x",
            "frame ped x y",
        ])),
        lines in prop::collection::vec(tracks_line(), 0..20),
        crlf in any::<bool>(),
    ) {
        let mut text = header.map(|h| format!("{h}\n")).unwrap_or_default();
        text += &lines.join(if crlf { "\r\n" } else { "\n" });
        readers_agree(text.as_bytes());
    }

    #[test]
    fn tracks_valid_rows_in_any_order(text in valid_rows()) {
        readers_agree(text.as_bytes());
        let whole = read_tracks(text.as_bytes(), "f");
        if let Err(e) = &whole {
            // The only possible error is the duplicate, named with both lines.
            let e = e.to_string();
            prop_assert!(e.contains("appears twice") && e.contains("also on line"), "{}", e);
        }
    }
}

/// Offset and length of the JSON header of a safetensors file.
fn header_span(bytes: &[u8]) -> (usize, usize) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (8, n)
}

fn load(bytes: &[u8]) {
    let store = WeightStore::from_bytes(bytes, "w");
    let model = VisionNet::from_bytes(bytes, "w");
    if store.is_err() {
        assert!(model.is_err());
    }
    if let Err(e) = model {
        assert!(!e.to_string().is_empty());
    }
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn weights_from_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        load(&bytes);
    }

    #[test]
    fn weights_with_an_arbitrary_header(
        json in prop::collection::vec(any::<u8>(), 0..200),
        declared in prop::option::of(any::<u64>()),
        tail in prop::collection::vec(any::<u8>(), 0..64),
    ) {
        let mut bytes = declared.unwrap_or(json.len() as u64).to_le_bytes().to_vec();
        bytes.extend(&json);
        bytes.extend(&tail);
        load(&bytes);
    }

    #[test]
    fn shipped_weights_truncated(cut in 0..SHIPPED.len()) {
        prop_assert!(VisionNet::from_bytes(&SHIPPED[..cut], "w").is_err());
    }

    #[test]
    fn shipped_weights_with_flipped_bytes(
        flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255, any::<bool>()), 1..6),
    ) {
        let mut bytes = SHIPPED.to_vec();
        let (start, len) = header_span(SHIPPED);
        for (at, mask, in_header) in flips {
            // Half the flips land in the length field or the JSON header, where they matter.
            let i = if in_header { at.index(start + len) } else { at.index(bytes.len()) };
            bytes[i] ^= mask;
        }
        load(&bytes);
    }

    #[test]
    fn shipped_weights_with_header_edits(
        at in any::<prop::sample::Index>(),
        remove in 0usize..40,
        insert in "[ -~]{0,40}",
    ) {
        let (start, len) = header_span(SHIPPED);
        let text = std::str::from_utf8(&SHIPPED[start..start + len]).unwrap();
        let mut i = start_char(text, at.index(len));
        let mut edited = text[..i].to_string();
        edited += &insert;
        i = start_char(text, (i + remove).min(len));
        edited += &text[i..];
        for keep_length in [false, true] {
            let mut header = edited.clone().into_bytes();
            if keep_length {
                header.resize(len, b' ');
            }
            let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
            bytes.extend(&header);
            bytes.extend(&SHIPPED[start + len..]);
            load(&bytes);
        }
    }
}

/// The largest char boundary of `text` at or before `i`.
fn start_char(text: &str, mut i: usize) -> usize {
    while !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

#[test]
fn shipped_weights_load() {
    VisionNet::from_bytes(SHIPPED, "shipped").unwrap();
}
