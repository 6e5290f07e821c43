//! Every bad tracks file of the README's "Input format, errors and exit codes", through both
//! readers: the whole-file one (`read_tracks`, used by `eval` and Python) and the streaming
//! one (`read_frames`, used by `predict`). Each case works as documented or fails with
//! `file:line: column: what was wrong`, the same from both.

use std::io::BufReader;

use visionnet_core::data::{observation, read_frames, read_tracks, FrameSpan, Tracks};

fn last(n: usize) -> FrameSpan {
    FrameSpan {
        before: n,
        after: 0,
        at: None,
    }
}

fn both(bytes: &[u8]) -> (Result<Tracks, String>, Result<Tracks, String>) {
    let whole = read_tracks(bytes, "t.csv").map_err(|e| e.to_string());
    let streamed = read_frames(BufReader::new(bytes), "t.csv", last(8))
        .map(|(t, _)| t)
        .map_err(|e| e.to_string());
    (whole, streamed)
}

fn fails(bytes: &[u8], message: &str) {
    let (whole, streamed) = both(bytes);
    assert_eq!(whole.unwrap_err(), message);
    assert_eq!(streamed.unwrap_err(), message);
}

const HEADER: &str = "frame,agent_id,x,y\n";

fn csv(rows: &[&str]) -> Vec<u8> {
    let mut text = HEADER.to_string();
    for r in rows {
        text += r;
        text.push('\n');
    }
    text.into_bytes()
}

#[test]
fn malformed_rows() {
    fails(&csv(&["1,2,3"]), "t.csv:2: row: expected 4 fields, found 3");
    fails(
        &csv(&["1,2,3,4", "1,2,3,4,5"]),
        "t.csv:3: row: expected 4 fields, found 5",
    );
    fails(b"1 2 3\n", "t.csv:1: row: expected 4 fields, found 3");
    fails(&csv(&["1,2,abc,4"]), "t.csv:2: x: `abc` is not a number");
    fails(&csv(&["1,2,,4"]), "t.csv:2: x: `` is not a number");
    fails(&csv(&["1,2,3,NaN"]), "t.csv:2: y: `NaN` is not finite");
    fails(&csv(&["1,2,-inf,0"]), "t.csv:2: x: `-inf` is not finite");
    fails(
        &csv(&["1,2,1e30,0"]),
        "t.csv:2: x: `1e30` is out of range (|x| <= 1e7 m)",
    );
    fails(
        &csv(&["1,2,0,-1e30"]),
        "t.csv:2: y: `-1e30` is out of range (|y| <= 1e7 m)",
    );
    fails(
        &csv(&["1.5,2,0,0"]),
        "t.csv:2: frame: `1.5` is not an integer frame id (|id| <= 9e15)",
    );
    fails(&csv(&["1,,0,0"]), "t.csv:2: agent_id: empty agent id");
}

#[test]
fn header_columns() {
    fails(
        b"frame,agent_id,x\n1,2,3\n",
        "t.csv:1: y: required column missing from the header",
    );
    fails(
        b"frame,agent_id,x,y,speed\n",
        "t.csv:1: speed: unknown column (expected frame, agent_id, x, y, width, type, timestamp)",
    );
    fails(b"frame,agent_id,x,y,y\n", "t.csv:1: y: column named twice");
    fails(
        b"frame ped x y\n1 2 3 4\n",
        "t.csv:1: frame: `frame` is not a number (whitespace format is `frame ped x y` \
         without header; use commas for a CSV with a header)",
    );
    fails(
        b"frame,agent_id,x,y,width\n1,2,0,0,0\n",
        "t.csv:2: width: `0` must be positive and at most 100 m",
    );
    // Optional columns may be empty; a header's columns come in any order.
    let (whole, streamed) = both(b"y,type,frame,x,agent_id,width\n2,,1,3,4,\n");
    let (w, s) = (whole.unwrap(), streamed.unwrap());
    assert_eq!(w.points, s.points);
    assert_eq!(
        (w.points[0].x, w.points[0].y, w.points[0].width),
        (3.0, 2.0, None)
    );
}

#[test]
fn empty_and_header_only() {
    fails(b"", "t.csv: no rows");
    fails(b"\n\n   \n# a comment\n", "t.csv: no rows");
    fails(HEADER.as_bytes(), "t.csv: header but no rows");
    fails(
        b"frame,agent_id,x,y\n\n# still nothing\n",
        "t.csv: header but no rows",
    );
}

#[test]
fn duplicates_name_both_lines() {
    let bytes = csv(&["10,1,0,0", "10,2,0,0", "20,1,0,0", "10,1,5,5"]);
    fails(
        &bytes,
        "t.csv:5: agent_id: agent 1 appears twice in frame 10 (also on line 2)",
    );
    // Sorted input: found where it happens, before the rest of the file is read.
    let bytes = csv(&["10,1,0,0", "10,1,1,1", "20,1,0,0", "20,x,0,0"]);
    fails(
        &bytes,
        "t.csv:3: agent_id: agent 1 appears twice in frame 10 (also on line 2)",
    );
}

#[test]
fn non_utf8_and_overlong_lines() {
    let mut bytes = csv(&["1,2,0,0"]);
    bytes.extend_from_slice(b"2,2,0,\x80\n");
    fails(&bytes, "t.csv:3: y: not UTF-8 text (byte 7 of the line)");
    fails(
        b"\xc3\x28 1 2 3\n",
        "t.csv:1: row: not UTF-8 text (byte 1 of the line)",
    );
    // Latin-1 in a free-text column.
    fails(
        b"frame,agent_id,x,y,type\n1,2,0,0,caf\xe9\n",
        "t.csv:2: type: not UTF-8 text (byte 12 of the line)",
    );
    let mut long = b"1 2 0 0\n".to_vec();
    long.extend(vec![b'1'; 100_000]);
    fails(&long, "t.csv:2: row: line longer than 65536 bytes");
}

#[test]
fn documented_successes() {
    // BOM, CRLF, comments, blank lines, float ids, spaces and tabs mixed.
    let (w, s) =
        both(b"\xef\xbb\xbf# ETH/UCY\r\n780.0\t1.0\t8.46\t3.59\r\n\r\n790 1  9.57 3.79\r\n");
    assert_eq!(w.unwrap().frames, vec![780, 790]);
    assert_eq!(s.unwrap().frames, vec![780, 790]);
    // Unsorted rows are sorted, by both readers, to the same rows.
    let bytes = csv(&[
        "30,2,3,0", "10,1,1,0", "20,2,2,0", "10,2,1,1", "30,1,3,1", "20,1,2,1",
    ]);
    let (w, s) = both(&bytes);
    let (w, s) = (w.unwrap(), s.unwrap());
    assert_eq!(w.frames, vec![10, 20, 30]);
    assert_eq!(w.points, s.points);
    let keys: Vec<_> = w
        .points
        .iter()
        .map(|p| (p.frame, p.agent_id.as_number().unwrap()))
        .collect();
    assert_eq!(keys, [(10, 1), (10, 2), (20, 1), (20, 2), (30, 1), (30, 2)]);
    // Coordinates up to the bound are kept exactly.
    let (w, _) = both(&csv(&["1,1,10000000,-10000000"]));
    assert_eq!(w.unwrap().points[0].x, 1e7);
}

#[test]
fn gaps_and_uneven_steps() {
    // Frames 0..=90 step 10 except 40 is missing; agent 2 misses frame 60, agent 3 starts
    // at 70. Observation: the last 8 unique frame ids (gaps in ids are not checked, SPEC §1).
    let mut rows = Vec::new();
    for f in [0, 10, 20, 30, 50, 60, 70, 80, 90] {
        rows.push(format!("{f},1,{f},0"));
        if f != 60 {
            rows.push(format!("{f},2,{f},1"));
        }
        if f >= 70 {
            rows.push(format!("{f},3,{f},2"));
        }
    }
    let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
    let (w, s) = both(&csv(&refs));
    let (w, s) = (w.unwrap(), s.unwrap());
    assert_eq!(w.frame_step, 10);
    assert_eq!(s.frames, vec![10, 20, 30, 50, 60, 70, 80, 90]);
    let obs = observation(&s, 8, None, 0.5).unwrap();
    assert_eq!(obs.frames, s.frames);
    assert_eq!(
        obs.agents.iter().map(|a| a.id.clone()).collect::<Vec<_>>(),
        [1]
    );
    assert_eq!(obs.skipped, [2, 3]);
    let obs_whole = observation(&w, 8, None, 0.5).unwrap();
    assert_eq!(obs_whole.agents, obs.agents);
}
