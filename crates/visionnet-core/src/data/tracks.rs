//! Reading tracks files.
//!
//! Two formats, told apart by the first non-blank, non-comment line:
//!
//! - CSV with a header naming the columns `frame`, `agent_id`, `x`, `y` (required) and
//!   `width` (metres), `type` (free text), `timestamp` (seconds) (optional), in any order;
//! - the ETH/UCY whitespace format `frame ped x y` (tabs or spaces, no header); frame and
//!   pedestrian ids may be written as floats such as `780.0`.
//!
//! Agent ids are any non-empty token ([`AgentId`]: `ped_1`, a UUID, `12`). A `timestamp`
//! column gives every row's time, which [`resample`](mod@super::resample) uses to bring the rows to the
//! model's step.
//!
//! Blank lines and lines starting with `#` are skipped; a UTF-8 byte-order mark and `\r\n`
//! line ends are accepted. Rows may come in any order; they are sorted by (frame, agent).
//! Every malformed row is an [`Error::Csv`] naming the file, the line and the column: a wrong
//! number of fields, a non-number, NaN or infinity, a non-integer frame id, an empty agent
//! id, a coordinate beyond
//! [`MAX_ABS_COORDINATE`], a width outside `(0, MAX_WIDTH]`, bytes that are not UTF-8, a line
//! longer than [`MAX_LINE_BYTES`], a duplicate (frame, agent).
//!
//! Reading is streamed: [`TrackRows`] yields the rows of any [`BufRead`] one at a time, and
//! holds one line. [`read_tracks`] collects them all; [`FrameCollector`] (behind
//! [`read_frames`]) keeps only the rows of the frames a prediction needs, so its memory is
//! bounded by those frames whatever the size of the file.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use super::agent_id::AgentId;
use crate::error::{Error, Result};

/// Largest accepted `|x|` or `|y|`, metres (10 000 km: room for UTM coordinates). Beyond it
/// the positions of two agents can no longer be told apart to a millimetre in `f64` after
/// the change to a target's frame, so such a row is an error rather than silent garbage.
pub const MAX_ABS_COORDINATE: f64 = 1.0e7;

/// Largest accepted agent width, metres.
pub const MAX_WIDTH: f64 = 100.0;

/// Largest accepted `|frame|`: frame ids are exact integers in `f64` up to here.
pub const MAX_ABS_ID: f64 = 9.0e15;

/// Longest accepted line, bytes (newline excluded); a longer one is an error, so a file
/// without newlines cannot fill memory.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// One observation of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPoint {
    pub frame: i64,
    pub agent_id: AgentId,
    /// Metres in the world plane.
    pub x: f64,
    pub y: f64,
    /// Agent width in metres, when the file gives one.
    pub width: Option<f64>,
    /// Agent type, when the file gives one.
    pub kind: Option<String>,
    /// Seconds, when the file has a `timestamp` column.
    pub timestamp: Option<f64>,
}

/// The rows of one tracks file, sorted by (frame, agent).
#[derive(Debug, Clone)]
pub struct Tracks {
    /// Name used in messages (the path, or `<stdin>`).
    pub name: String,
    /// Sorted rows.
    pub points: Vec<TrackPoint>,
    /// Unique frame ids, increasing.
    pub frames: Vec<i64>,
    /// Row range of each unique frame in `points`.
    frame_rows: Vec<std::ops::Range<usize>>,
    /// The most common difference of consecutive unique frame ids (1 for a single frame).
    pub frame_step: i64,
}

fn duplicate(name: &str, agent: &AgentId, frame: i64, first: usize, second: usize) -> Error {
    Error::Csv {
        file: name.to_string(),
        line: second.max(first),
        column: "agent_id".into(),
        reason: format!(
            "agent {agent} appears twice in frame {frame} (also on line {})",
            second.min(first)
        ),
    }
}

impl Tracks {
    /// Builds sorted tracks from `(line, row)` pairs; rejects a duplicate (frame, agent),
    /// naming both lines.
    pub fn from_rows(name: &str, rows: Vec<(usize, TrackPoint)>) -> Result<Self> {
        let mut rows = rows;
        rows.sort_by(|(la, a), (lb, b)| {
            (a.frame, &a.agent_id, la).cmp(&(b.frame, &b.agent_id, lb))
        });
        for pair in rows.windows(2) {
            let (l0, a) = &pair[0];
            let (l1, b) = &pair[1];
            if a.frame == b.frame && a.agent_id == b.agent_id {
                return Err(duplicate(name, &a.agent_id, a.frame, *l0, *l1));
            }
        }
        let points: Vec<TrackPoint> = rows.into_iter().map(|(_, p)| p).collect();
        let mut frames = Vec::new();
        let mut frame_rows = Vec::new();
        let mut start = 0;
        for k in 1..=points.len() {
            if k == points.len() || points[k].frame != points[start].frame {
                frames.push(points[start].frame);
                frame_rows.push(start..k);
                start = k;
            }
        }
        let frame_step = most_common_step(&frames);
        Ok(Self {
            name: name.to_string(),
            points,
            frames,
            frame_rows,
            frame_step,
        })
    }

    /// The rows of the `k`-th unique frame.
    pub fn frame_points(&self, k: usize) -> &[TrackPoint] {
        &self.points[self.frame_rows[k].clone()]
    }

    /// Index of a frame id among the unique frames.
    pub fn frame_index(&self, frame: i64) -> Option<usize> {
        self.frames.binary_search(&frame).ok()
    }

    /// The row of `agent` in the `k`-th unique frame.
    pub fn point(&self, k: usize, agent: &AgentId) -> Option<&TrackPoint> {
        let rows = self.frame_points(k);
        rows.binary_search_by(|p| p.agent_id.cmp(agent))
            .ok()
            .map(|i| &rows[i])
    }

    /// Positions of `agent` in the unique frames `range`, or `None` when it misses one.
    pub fn positions(
        &self,
        agent: &AgentId,
        range: std::ops::Range<usize>,
    ) -> Option<Vec<[f64; 2]>> {
        if range.end > self.frames.len() {
            return None;
        }
        range
            .map(|k| self.point(k, agent).map(|p| [p.x, p.y]))
            .collect()
    }
}

/// The most common difference of consecutive ids (1 for fewer than two); ties go to the
/// smaller step, so the answer does not depend on hash order.
pub fn most_common_step(frames: &[i64]) -> i64 {
    let mut counts: HashMap<i64, usize> = HashMap::new();
    for w in frames.windows(2) {
        *counts.entry(w[1] - w[0]).or_default() += 1;
    }
    counts
        .into_iter()
        .max_by_key(|&(step, n)| (n, std::cmp::Reverse(step)))
        .map_or(1, |(step, _)| step)
}

fn open(path: &Path) -> Result<Box<dyn BufRead>> {
    if path.as_os_str() == "-" {
        return Ok(Box::new(std::io::stdin().lock()));
    }
    let file = std::fs::File::open(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(Box::new(BufReader::with_capacity(1 << 16, file)))
}

fn display_name(path: &Path) -> String {
    if path.as_os_str() == "-" {
        "<stdin>".to_string()
    } else {
        path.display().to_string()
    }
}

/// Reads a whole tracks file from a path; `-` reads standard input.
pub fn read_tracks_path(path: &Path) -> Result<Tracks> {
    let reader = open(path)?;
    read_tracks(reader, &display_name(path))
}

/// Reads a whole tracks file from any reader; `name` appears in error messages. The same
/// checks, in the same order, as [`read_frames`], which keeps only some frames.
pub fn read_tracks<R: Read>(reader: R, name: &str) -> Result<Tracks> {
    read_frames(BufReader::new(reader), name, FrameSpan::ALL).map(|(tracks, _)| tracks)
}

/// Parses the text of a tracks file; `name` appears in error messages.
pub fn parse_tracks(text: &str, name: &str) -> Result<Tracks> {
    read_tracks(text.as_bytes(), name)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Column {
    Frame,
    Agent,
    X,
    Y,
    Width,
    Kind,
    Timestamp,
}

impl Column {
    fn name(self) -> &'static str {
        match self {
            Column::Frame => "frame",
            Column::Agent => "agent_id",
            Column::X => "x",
            Column::Y => "y",
            Column::Width => "width",
            Column::Kind => "type",
            Column::Timestamp => "timestamp",
        }
    }
}

/// How the rows of a file are laid out, known from its first line.
#[derive(Debug, Clone)]
struct Layout {
    csv: bool,
    columns: Vec<Column>,
}

impl Layout {
    fn split<'a>(&self, line: &'a str) -> Vec<&'a str> {
        if self.csv {
            line.split(',')
                .map(|f| f.trim().trim_matches('"'))
                .collect()
        } else {
            line.split_whitespace().collect()
        }
    }
}

const DEFAULT_COLUMNS: [Column; 4] = [Column::Frame, Column::Agent, Column::X, Column::Y];

/// The rows of a tracks file, one at a time, from any [`BufRead`]: an iterator of
/// `(line number, row)` that holds one line in memory. It stops after the first error.
/// An empty file, or one of only a header, yields nothing: see [`TrackRows::no_rows_error`].
pub struct TrackRows<R> {
    reader: R,
    name: String,
    line: usize,
    buf: Vec<u8>,
    layout: Option<Layout>,
    header: bool,
    done: bool,
}

impl<R: BufRead> TrackRows<R> {
    /// Rows of `reader`; `name` appears in error messages.
    pub fn new(reader: R, name: &str) -> Self {
        Self {
            reader,
            name: name.to_string(),
            line: 0,
            buf: Vec::new(),
            layout: None,
            header: false,
            done: false,
        }
    }

    /// The file name used in messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether the file began with a header line.
    pub fn has_header(&self) -> bool {
        self.header
    }

    /// Whether the file has a `timestamp` column (known once the first row is read).
    pub fn has_timestamps(&self) -> bool {
        self.layout
            .as_ref()
            .is_some_and(|l| l.columns.contains(&Column::Timestamp))
    }

    /// The error for a file that yielded no row: `no rows`, or `header but no rows`.
    pub fn no_rows_error(&self) -> Error {
        Error::Tracks {
            file: self.name.clone(),
            reason: if self.header {
                "header but no rows".into()
            } else {
                "no rows".into()
            },
        }
    }

    fn fail(&self, column: &str, reason: String) -> Error {
        Error::Csv {
            file: self.name.clone(),
            line: self.line,
            column: column.to_string(),
            reason,
        }
    }

    /// Reads the next line into `buf`, without its line end; `false` at the end of input.
    fn next_line(&mut self) -> Result<bool> {
        self.buf.clear();
        let limit = MAX_LINE_BYTES as u64 + 2;
        let n = (&mut self.reader)
            .take(limit)
            .read_until(b'\n', &mut self.buf)
            .map_err(|source| Error::Io {
                path: self.name.clone().into(),
                source,
            })?;
        if n == 0 {
            return Ok(false);
        }
        self.line += 1;
        if self.buf.last() == Some(&b'\n') {
            self.buf.pop();
        }
        if self.buf.last() == Some(&b'\r') {
            self.buf.pop();
        }
        if self.buf.len() > MAX_LINE_BYTES {
            return Err(self.fail("row", format!("line longer than {MAX_LINE_BYTES} bytes")));
        }
        if self.line == 1 && self.buf.starts_with(b"\xef\xbb\xbf") {
            self.buf.drain(..3);
        }
        Ok(true)
    }

    /// The column (name) holding byte `at` of the current line, for a UTF-8 error.
    fn column_at(&self, at: usize) -> String {
        let prefix = &self.buf[..at];
        let index = match &self.layout {
            Some(l) if l.csv => prefix.iter().filter(|&&b| b == b',').count(),
            Some(_) => String::from_utf8_lossy(prefix)
                .split_whitespace()
                .count()
                .saturating_sub(usize::from(
                    !prefix.last().is_some_and(|b| b.is_ascii_whitespace()),
                )),
            None => return "row".into(),
        };
        self.layout
            .as_ref()
            .and_then(|l| l.columns.get(index))
            .map_or("row".into(), |c| c.name().into())
    }

    /// Learns the layout from the first line; `Some(row)` when that line is already data.
    fn first_line(&mut self, text: &str) -> Result<Option<TrackPoint>> {
        let csv = text.contains(',');
        let mut layout = Layout {
            csv,
            columns: DEFAULT_COLUMNS.to_vec(),
        };
        let fields = layout.split(text);
        let has_header = fields.first().is_some_and(|f| f.parse::<f64>().is_err());
        if !has_header {
            self.layout = Some(layout);
            return self.row(text).map(Some);
        }
        if !csv {
            return Err(self.fail(
                "frame",
                format!(
                    "`{}` is not a number (whitespace format is `frame ped x y` without header; \
                     use commas for a CSV with a header)",
                    fields[0]
                ),
            ));
        }
        let mut cols = Vec::new();
        for field in &fields {
            let col =
                match field.to_ascii_lowercase().as_str() {
                    "frame" | "frame_id" => Column::Frame,
                    "agent_id" | "agent" | "id" | "ped" | "ped_id" => Column::Agent,
                    "x" => Column::X,
                    "y" => Column::Y,
                    "width" => Column::Width,
                    "type" => Column::Kind,
                    "timestamp" | "time" => Column::Timestamp,
                    other => return Err(self.fail(
                        if other.is_empty() { "header" } else { other },
                        "unknown column (expected frame, agent_id, x, y, width, type, timestamp)"
                            .into(),
                    )),
                };
            if cols.contains(&col) {
                return Err(self.fail(field, "column named twice".into()));
            }
            cols.push(col);
        }
        for need in DEFAULT_COLUMNS {
            if !cols.contains(&need) {
                return Err(self.fail(
                    need.name(),
                    "required column missing from the header".into(),
                ));
            }
        }
        layout.columns = cols;
        self.layout = Some(layout);
        self.header = true;
        Ok(None)
    }

    /// Parses one data line.
    fn row(&self, text: &str) -> Result<TrackPoint> {
        let layout = self.layout.as_ref().expect("layout is known before rows");
        let fields = layout.split(text);
        if fields.len() != layout.columns.len() {
            return Err(self.fail(
                "row",
                format!(
                    "expected {} fields, found {}",
                    layout.columns.len(),
                    fields.len()
                ),
            ));
        }
        let mut point = TrackPoint {
            frame: 0,
            agent_id: AgentId::Number(0),
            x: 0.0,
            y: 0.0,
            width: None,
            kind: None,
            timestamp: None,
        };
        for (&col, &field) in layout.columns.iter().zip(&fields) {
            let number = || -> Result<f64> {
                let v: f64 = field
                    .parse()
                    .map_err(|_| self.fail(col.name(), format!("`{field}` is not a number")))?;
                if !v.is_finite() {
                    return Err(self.fail(col.name(), format!("`{field}` is not finite")));
                }
                Ok(v)
            };
            let integer = || -> Result<i64> {
                let v = number()?;
                if v.fract() != 0.0 || v.abs() > MAX_ABS_ID {
                    return Err(self.fail(
                        col.name(),
                        format!("`{field}` is not an integer frame id (|id| <= {MAX_ABS_ID:e})"),
                    ));
                }
                Ok(v as i64)
            };
            let coordinate = || -> Result<f64> {
                let v = number()?;
                if v.abs() > MAX_ABS_COORDINATE {
                    return Err(self.fail(
                        col.name(),
                        format!(
                            "`{field}` is out of range (|{}| <= {MAX_ABS_COORDINATE:e} m)",
                            col.name()
                        ),
                    ));
                }
                Ok(v)
            };
            match col {
                Column::Frame => point.frame = integer()?,
                Column::Agent => {
                    point.agent_id = AgentId::parse(field)
                        .ok_or_else(|| self.fail("agent_id", "empty agent id".into()))?
                }
                Column::Timestamp => point.timestamp = Some(number()?),
                Column::X => point.x = coordinate()?,
                Column::Y => point.y = coordinate()?,
                Column::Width => {
                    if !field.is_empty() {
                        let w = number()?;
                        if !(w > 0.0 && w <= MAX_WIDTH) {
                            return Err(self.fail(
                                "width",
                                format!("`{field}` must be positive and at most {MAX_WIDTH} m"),
                            ));
                        }
                        point.width = Some(w);
                    }
                }
                Column::Kind => {
                    if !field.is_empty() {
                        point.kind = Some(field.to_string());
                    }
                }
            }
        }
        Ok(point)
    }

    fn advance(&mut self) -> Result<Option<(usize, TrackPoint)>> {
        loop {
            if !self.next_line()? {
                return Ok(None);
            }
            let buf = std::mem::take(&mut self.buf);
            let result = match std::str::from_utf8(&buf) {
                Err(e) => {
                    self.buf = buf;
                    let at = e.valid_up_to();
                    return Err(self.fail(
                        &self.column_at(at),
                        format!("not UTF-8 text (byte {} of the line)", at + 1),
                    ));
                }
                Ok(text) => {
                    let text = text.trim();
                    if text.is_empty() || text.starts_with('#') {
                        Ok(None)
                    } else if self.layout.is_none() {
                        self.first_line(text)
                    } else {
                        self.row(text).map(Some)
                    }
                }
            };
            self.buf = buf;
            if let Some(point) = result? {
                return Ok(Some((self.line, point)));
            }
        }
    }
}

impl<R: BufRead> Iterator for TrackRows<R> {
    type Item = Result<(usize, TrackPoint)>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.advance() {
            Ok(Some(row)) => Some(Ok(row)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

/// Which frames a [`FrameCollector`] keeps: the `before` largest frame ids `<= at` (all ids
/// when `at` is `None`) and the `after` smallest ids `> at`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSpan {
    pub before: usize,
    pub after: usize,
    pub at: Option<i64>,
}

impl FrameSpan {
    /// Every frame of the file.
    pub const ALL: FrameSpan = FrameSpan {
        before: usize::MAX,
        after: 0,
        at: None,
    };
}

type FrameRows = BTreeMap<i64, Vec<(usize, TrackPoint)>>;

/// Keeps, from a stream of rows in any order, only the rows of the frames of a
/// [`FrameSpan`]; memory is bounded by the rows of `before + after` frames (plus one frame's
/// agent ids for the duplicate check), whatever the length of the stream.
///
/// Every row is parsed and checked by [`TrackRows`]. A duplicate (frame, agent) is found
/// among the kept frames always, and anywhere in the file when each frame's rows are
/// contiguous (a file sorted by frame); a duplicate inside a dropped frame of a file whose
/// frames are interleaved is not seen (it would need the whole file in memory).
#[derive(Debug)]
pub struct FrameCollector {
    name: String,
    span: FrameSpan,
    before: FrameRows,
    after: FrameRows,
    held: usize,
    peak: usize,
    rows_seen: usize,
    run_frame: Option<i64>,
    run_agents: HashMap<AgentId, usize>,
}

impl FrameCollector {
    pub fn new(name: &str, span: FrameSpan) -> Self {
        Self {
            name: name.to_string(),
            span,
            before: BTreeMap::new(),
            after: BTreeMap::new(),
            held: 0,
            peak: 0,
            rows_seen: 0,
            run_frame: None,
            run_agents: HashMap::new(),
        }
    }

    /// Offers one row (with its line number).
    pub fn push(&mut self, line: usize, point: TrackPoint) -> Result<()> {
        self.rows_seen += 1;
        if self.run_frame != Some(point.frame) {
            self.run_frame = Some(point.frame);
            self.run_agents.clear();
        }
        if let Some(first) = self.run_agents.insert(point.agent_id.clone(), line) {
            return Err(duplicate(
                &self.name,
                &point.agent_id,
                point.frame,
                first,
                line,
            ));
        }
        let frame = point.frame;
        let (map, limit, drop_largest) = match self.span.at {
            Some(at) if frame > at => (&mut self.after, self.span.after, true),
            _ => (&mut self.before, self.span.before, false),
        };
        if limit == 0 {
            return Ok(());
        }
        if map.len() == limit && !map.contains_key(&frame) {
            let (&low, _) = map.first_key_value().expect("limit > 0");
            let (&high, _) = map.last_key_value().expect("limit > 0");
            if (drop_largest && frame > high) || (!drop_largest && frame < low) {
                return Ok(());
            }
            let evicted = if drop_largest {
                map.pop_last()
            } else {
                map.pop_first()
            };
            self.held -= evicted.map_or(0, |(_, rows)| rows.len());
        }
        map.entry(frame).or_default().push((line, point));
        self.held += 1;
        self.peak = self.peak.max(self.held);
        Ok(())
    }

    /// Rows offered so far.
    pub fn rows_seen(&self) -> usize {
        self.rows_seen
    }

    /// Rows held now.
    pub fn rows_held(&self) -> usize {
        self.held
    }

    /// The most rows held at any time.
    pub fn peak_rows(&self) -> usize {
        self.peak
    }

    /// The kept rows as [`Tracks`] (which checks them for duplicates).
    pub fn finish(self) -> Result<Tracks> {
        let mut rows = Vec::with_capacity(self.held);
        for (_, frame_rows) in self.before.into_iter().chain(self.after) {
            rows.extend(frame_rows);
        }
        Tracks::from_rows(&self.name, rows)
    }
}

/// What [`read_frames`] saw besides the kept rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamStats {
    /// Rows read from the file.
    pub rows_read: usize,
    /// The most rows held in memory at once.
    pub peak_rows_held: usize,
}

/// Streams a tracks file and keeps the frames of `span` only (see [`FrameCollector`]).
/// Fails on the first malformed row, and on an empty file. A file with a `timestamp` column
/// is kept whole: its rows are brought to the model's step by time ([`resample`](mod@super::resample)), so
/// which of them a prediction needs is known only then.
pub fn read_frames<R: BufRead>(
    reader: R,
    name: &str,
    span: FrameSpan,
) -> Result<(Tracks, StreamStats)> {
    let mut rows = TrackRows::new(reader, name);
    let mut collector: Option<FrameCollector> = None;
    while let Some(row) = rows.next() {
        let (line, point) = row?;
        // The layout is known once the first row is read.
        let span = if rows.has_timestamps() {
            FrameSpan::ALL
        } else {
            span
        };
        collector
            .get_or_insert_with(|| FrameCollector::new(name, span))
            .push(line, point)?;
    }
    let Some(collector) = collector else {
        return Err(rows.no_rows_error());
    };
    let stats = StreamStats {
        rows_read: collector.rows_seen(),
        peak_rows_held: collector.peak_rows(),
    };
    if collector.rows_held() == 0 {
        return Err(Error::Tracks {
            file: name.to_string(),
            reason: match span.at {
                Some(at) => format!("no rows at or before frame {at}"),
                None => "no rows kept".into(),
            },
        });
    }
    Ok((collector.finish()?, stats))
}

/// [`read_frames`] on a path; `-` reads standard input.
pub fn read_frames_path(path: &Path, span: FrameSpan) -> Result<(Tracks, StreamStats)> {
    let reader = open(path)?;
    read_frames(reader, &display_name(path), span)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        parse_tracks(text, "t.csv").unwrap_err().to_string()
    }

    #[test]
    fn eth_format_with_float_ids() {
        let t = parse_tracks(
            "780.0\t1.0\t8.46\t3.59\n790 1 9.57 3.79\n780\t2.0\t1\t2\n",
            "f",
        )
        .unwrap();
        assert_eq!(t.frames, vec![780, 790]);
        assert_eq!(t.frame_step, 10);
        assert_eq!(t.points.len(), 3);
        assert_eq!(t.point(0, &2.into()).unwrap().x, 1.0);
        assert_eq!(
            t.positions(&1.into(), 0..2).unwrap(),
            vec![[8.46, 3.59], [9.57, 3.79]]
        );
        assert!(t.positions(&2.into(), 0..2).is_none());
    }

    #[test]
    fn csv_any_order_and_optional_columns() {
        let t = parse_tracks(
            "y,x,agent_id,frame,type,width\n2,1,7,20,car,1.8\n4,3,7,10,car,1.8\n0,0,8,10,,\n",
            "f",
        )
        .unwrap();
        assert_eq!(t.frames, vec![10, 20]);
        let p = t.point(0, &7.into()).unwrap();
        assert_eq!((p.x, p.y, p.width), (3.0, 4.0, Some(1.8)));
        assert_eq!(p.kind.as_deref(), Some("car"));
        assert_eq!(t.point(0, &8.into()).unwrap().width, None);
    }

    #[test]
    fn agent_ids_are_tokens() {
        let t = parse_tracks(
            "frame,agent_id,x,y\n1,ped_2,0,0\n1,10,1,0\n1,2.0,2,0\n2,ped_2,0,1\n1,\"b 7\",3,0\n",
            "f",
        )
        .unwrap();
        let shown: Vec<String> = t
            .frame_points(0)
            .iter()
            .map(|p| p.agent_id.to_string())
            .collect();
        assert_eq!(shown, ["2", "10", "b 7", "ped_2"]);
        assert_eq!(
            t.positions(&AgentId::parse("ped_2").unwrap(), 0..2),
            Some(vec![[0.0, 0.0], [0.0, 1.0]])
        );
        assert_eq!(
            err("frame,agent_id,x,y\n1,,3,4\n"),
            "t.csv:2: agent_id: empty agent id"
        );
        let dup = err("1 ped 0 0\n1 ped 1 1\n");
        assert!(dup.contains("agent ped appears twice in frame 1"), "{dup}");
    }

    #[test]
    fn timestamp_column_is_read() {
        let t = parse_tracks("frame,agent_id,x,y,timestamp\n3,a,0,0,1.25\n", "f").unwrap();
        assert_eq!(t.points[0].timestamp, Some(1.25));
        assert!(err("frame,agent_id,x,y,timestamp\n3,a,0,0,x\n").starts_with("t.csv:2: timestamp:"));
        let mut rows = TrackRows::new(&b"frame,agent_id,x,y,time\n1,1,0,0,0\n"[..], "r");
        assert!(rows.next().unwrap().is_ok() && rows.has_timestamps());
    }

    #[test]
    fn frame_step_is_the_most_common_difference() {
        let t = parse_tracks("0 1 0 0\n10 1 0 0\n20 1 0 0\n25 1 0 0\n45 1 0 0\n", "f").unwrap();
        assert_eq!(t.frame_step, 10);
    }

    #[test]
    fn errors_name_file_line_and_column() {
        assert_eq!(
            err("frame,agent_id,x,y\n1,2,3,4\n1,2,abc,4\n"),
            "t.csv:3: x: `abc` is not a number"
        );
        assert!(err("frame,agent_id,x,y\n1,2,NaN,4\n").starts_with("t.csv:2: x:"));
        assert!(err("frame,agent_id,x,y\n1,2,inf,4\n").contains("not finite"));
        assert!(err("frame,agent_id,x,y,speed\n").contains("speed: unknown column"));
        assert!(err("frame,agent_id,x\n").contains("y: required column missing"));
        assert!(err("frame,agent_id,x,y\n1,2,3\n").starts_with("t.csv:2: row: expected 4"));
        assert!(err("frame,agent_id,x,y\n1.5,2,3,4\n").contains("frame: `1.5` is not an integer"));
        let dup = err("frame,agent_id,x,y\n1,2,3,4\n2,2,3,4\n1,2,5,6\n");
        assert!(dup.starts_with("t.csv:4: agent_id:"), "{dup}");
        assert!(dup.contains("line 2"), "{dup}");
        assert!(err("").contains("no rows"));
        assert_eq!(err("frame,agent_id,x,y\n"), "t.csv: header but no rows");
        assert_eq!(err("# only a comment\n\n"), "t.csv: no rows");
        assert!(err("1 2 3\n").starts_with("t.csv:1: row:"));
        assert!(err("frame agent x y\n").contains("frame: `frame` is not a number"));
        assert!(err("frame,agent_id,x,y,width\n1,2,3,4,-1\n").contains("width"));
        assert!(err("frame,agent_id,x,y,width\n1,2,3,4,1e9\n").starts_with("t.csv:2: width:"));
        assert!(err("frame,frame,x,y\n").contains("frame: column named twice"));
        assert!(err("1 2 3 4\n1e16 2 3 4\n").starts_with("t.csv:2: frame:"));
    }

    #[test]
    fn huge_coordinates_are_rejected_large_ones_kept() {
        assert_eq!(
            err("frame,agent_id,x,y\n1,2,3,1e30\n"),
            "t.csv:2: y: `1e30` is out of range (|y| <= 1e7 m)"
        );
        assert!(err("1 2 -1e30 0\n").starts_with("t.csv:1: x: `-1e30` is out of range"));
        let t = parse_tracks("1 2 5000000.25 -9999999\n", "f").unwrap();
        assert_eq!((t.points[0].x, t.points[0].y), (5_000_000.25, -9_999_999.0));
    }

    #[test]
    fn unsorted_rows_are_sorted() {
        let t = parse_tracks("20 2 0 0\n10 2 1 1\n10 1 2 2\n", "f").unwrap();
        let keys: Vec<_> = t
            .points
            .iter()
            .map(|p| (p.frame, p.agent_id.as_number().unwrap()))
            .collect();
        assert_eq!(keys, vec![(10, 1), (10, 2), (20, 2)]);
    }

    #[test]
    fn reader_entry_bom_crlf_and_bad_utf8() {
        let t = read_tracks(&b"# comment\n\n1 1 0 0\n"[..], "r").unwrap();
        assert_eq!(t.frames, vec![1]);
        assert_eq!(t.frame_step, 1);
        let t = read_tracks(
            &b"\xef\xbb\xbfframe,agent_id,x,y\r\n1,1,0,0\r\n2,1,1,0"[..],
            "r",
        )
        .unwrap();
        assert_eq!(t.frames, vec![1, 2]);
        let e = read_tracks(&b"frame,agent_id,x,y\n1,1,0,0\n2,1,\xff1,0\n"[..], "r")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "r:3: x: not UTF-8 text (byte 5 of the line)");
        let e = read_tracks(&b"1 1 0 0\n2\t1 0 \xc3\n"[..], "r")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "r:2: y: not UTF-8 text (byte 7 of the line)");
        assert!(read_tracks(&[0xff, 0xfe, 0x00][..], "r").is_err());
    }

    #[test]
    fn overlong_line_is_an_error() {
        let mut text = b"1 1 0 0\n".to_vec();
        text.extend(vec![b'7'; MAX_LINE_BYTES + 10]);
        let e = read_tracks(&text[..], "r").unwrap_err().to_string();
        assert!(e.starts_with("r:2: row: line longer than"), "{e}");
    }

    fn span(before: usize, after: usize, at: Option<i64>) -> FrameSpan {
        FrameSpan { before, after, at }
    }

    fn stream(text: &str, s: FrameSpan) -> Result<(Tracks, StreamStats)> {
        read_frames(text.as_bytes(), "s", s)
    }

    #[test]
    fn collector_keeps_the_last_frames_in_any_order() {
        // frames 0..50 step 10 with two agents, written in a shuffled frame order.
        let order = [3, 0, 4, 1, 2];
        let mut text = String::new();
        for f in order {
            text += &format!("{} 1 {f} 0\n{} 2 0 {f}\n", f * 10, f * 10);
        }
        let (t, stats) = stream(&text, span(3, 0, None)).unwrap();
        assert_eq!(t.frames, vec![20, 30, 40]);
        assert_eq!(t.frame_step, 10);
        assert_eq!(stats.rows_read, 10);
        assert!(stats.peak_rows_held <= 8, "{stats:?}");
        let (t, _) = stream(&text, span(2, 2, Some(20))).unwrap();
        assert_eq!(t.frames, vec![10, 20, 30, 40]);
        let (t, _) = stream(&text, span(2, 1, Some(25))).unwrap();
        assert_eq!(t.frames, vec![10, 20, 30]);
        let e = stream(&text, span(2, 0, Some(-5))).unwrap_err().to_string();
        assert_eq!(e, "s: no rows at or before frame -5");
        // Same rows as the whole-file reader over the kept frames.
        let whole = parse_tracks(&text, "s").unwrap();
        let (t, _) = stream(&text, span(5, 0, None)).unwrap();
        assert_eq!(t.points, whole.points);
    }

    #[test]
    fn collector_finds_duplicates_and_bad_rows_anywhere() {
        // Sorted file: the duplicate is in a frame that is dropped, still found.
        let text = "0 1 0 0\n0 2 0 0\n0 1 5 5\n10 1 0 0\n20 1 0 0\n";
        let e = stream(text, span(1, 0, None)).unwrap_err().to_string();
        assert_eq!(
            e,
            "s:3: agent_id: agent 1 appears twice in frame 0 (also on line 1)"
        );
        // Interleaved duplicate in a kept frame: found when the frames are assembled.
        let text = "20 1 0 0\n10 1 0 0\n20 1 1 1\n";
        let e = stream(text, span(2, 0, None)).unwrap_err().to_string();
        assert!(
            e.starts_with("s:3: agent_id: agent 1 appears twice in frame 20"),
            "{e}"
        );
        // A malformed row after the kept frames is still an error.
        let e = stream("10 1 0 0\n20 1 0 0\n5 1 nan 0\n", span(1, 0, None))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "s:3: x: `nan` is not finite");
        assert_eq!(
            stream("", span(1, 0, None)).unwrap_err().to_string(),
            "s: no rows"
        );
        assert_eq!(
            stream("frame,agent_id,x,y\n", span(1, 0, None))
                .unwrap_err()
                .to_string(),
            "s: header but no rows"
        );
    }

    /// A reader of `frames` frames of `agents` rows each, generated on the fly.
    struct Generated {
        frames: usize,
        agents: usize,
        next: usize,
        pending: Vec<u8>,
    }

    impl Read for Generated {
        fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
            while self.pending.is_empty() && self.next < self.frames * self.agents {
                let (f, a) = (self.next / self.agents, self.next % self.agents);
                self.pending = format!("{} {a} {}.5 {a}\n", f * 10, f % 1000).into_bytes();
                self.next += 1;
            }
            let n = out.len().min(self.pending.len());
            out[..n].copy_from_slice(&self.pending[..n]);
            self.pending.drain(..n);
            Ok(n)
        }
    }

    #[test]
    fn collector_memory_is_bounded_by_the_kept_frames() {
        let reader = Generated {
            frames: 100_000,
            agents: 5,
            next: 0,
            pending: Vec::new(),
        };
        let (t, stats) =
            read_frames(BufReader::new(reader), "g", span(8, 12, Some(500_000))).unwrap();
        assert_eq!(stats.rows_read, 500_000);
        // 20 kept frames of 5 rows, plus at most one frame in passing.
        assert!(stats.peak_rows_held <= 21 * 5, "{stats:?}");
        assert_eq!(t.frames.len(), 20);
        assert_eq!(t.frames[7], 500_000);
        assert_eq!(t.frames[8], 500_010);
    }
}
