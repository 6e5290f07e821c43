//! Bringing a tracks file recorded at another rate to the model's step `dt`.
//!
//! The model observes and predicts at one fixed step (SPEC: `dt` = 0.4 s, 2.5 Hz). A file's
//! rows carry their time either through their frame ids and a frame rate ([`Clock::Fps`]:
//! frame id `f` is at `f / F` seconds) or through a `timestamp` column ([`Clock::Timestamps`]).
//! [`resample`] puts every agent's track on the times `T + n dt`, `T` the time of an anchor
//! frame (the last one by default, so a prediction starts exactly at the last observation):
//!
//! - where a row lies on the sample time (within 1 µs), its position is taken as it is, so
//!   when `F dt` is a whole number `k` of frames this is every `k`-th frame, exactly;
//! - otherwise the position is interpolated linearly between the agent's two rows around the
//!   sample time, when they are at most `dt` apart (a longer gap is a hole in the track: the
//!   agent is absent at that time, as it would be in a file at the model's rate);
//! - a file whose step (the most common gap between an agent's consecutive rows) is longer
//!   than `dt` is refused, naming the step: interpolating would invent motion the file does
//!   not hold.
//!
//! The resampled rows keep the input's clock: their frame ids are the input's frame ids at the
//! sample times, rounded to whole frames, and [`Resampled::times`] holds their times exactly (they
//! may fall between two frames), so outputs can name frames the user recognises.

use std::collections::{BTreeMap, HashMap};

use super::agent_id::AgentId;
use super::tracks::{TrackPoint, Tracks};
use crate::error::{Error, Result};

/// How a file's rows map to time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Clock {
    /// Frame ids count frames at this many per second.
    Fps(f64),
    /// Each row's `timestamp` column, seconds.
    Timestamps,
}

/// A file's rows on the model's step, with the input's clock kept.
#[derive(Debug, Clone)]
pub struct Resampled {
    /// The rows at the sample times; frame ids are the input's, rounded to whole frames.
    pub tracks: Tracks,
    /// The time of each of `tracks.frames`, seconds.
    pub times: Vec<f64>,
    /// The model's step, seconds.
    pub dt: f64,
    /// The clock the rows were read with.
    pub clock: Clock,
    /// The frame id (of `tracks`) of the anchor's sample, and its time.
    pub anchor: i64,
    pub anchor_time: f64,
    /// Positions taken from a row on the sample time.
    pub exact: usize,
    /// Positions interpolated between two rows.
    pub interpolated: usize,
    /// Input frame id = `offset + rate * time`.
    rate: f64,
    offset: f64,
}

/// Two times closer than this (seconds) are the same time.
const TIME_EPS: f64 = 1e-6;

impl Resampled {
    /// The input's frame id at `time` seconds (exact, possibly between two frames).
    pub fn frame_at(&self, time: f64) -> f64 {
        self.offset + self.rate * time
    }

    /// The `count` sample times after the anchor, with the input's frame id of each:
    /// `(frame, time)`.
    pub fn following(&self, count: usize) -> Vec<(f64, f64)> {
        (1..=count)
            .map(|k| {
                let t = self.anchor_time + k as f64 * self.dt;
                (self.frame_at(t), t)
            })
            .collect()
    }

    /// The exact input frame id and time of the unique frame `frame` of `tracks`.
    pub fn clock_of(&self, frame: i64) -> Option<(f64, f64)> {
        let k = self.tracks.frame_index(frame)?;
        Some((self.frame_at(self.times[k]), self.times[k]))
    }

    /// One line saying what was done, for a note on stderr.
    pub fn describe(&self) -> String {
        let source = match self.clock {
            Clock::Fps(fps) => format!("frames at {fps} fps"),
            Clock::Timestamps => "rows by their timestamps".to_string(),
        };
        let every = match self.clock {
            Clock::Fps(fps) => whole(fps * self.dt),
            Clock::Timestamps => None,
        };
        let how = match (self.interpolated, every) {
            (0, Some(k)) => format!("every {k}{} frame taken", ordinal(k)),
            (0, None) => "every position taken from a row on the step".to_string(),
            (n, _) => format!(
                "{n} of {} positions interpolated linearly between the two nearest rows",
                n + self.exact
            ),
        };
        format!(
            "{source} resampled to the model's step of {} s: {how}",
            self.dt
        )
    }
}

fn whole(v: f64) -> Option<i64> {
    let r = v.round();
    ((v - r).abs() < 1e-9 && r >= 1.0).then_some(r as i64)
}

fn ordinal(k: i64) -> &'static str {
    match (k % 10, k % 100) {
        (1, r) if r != 11 => "st",
        (2, r) if r != 12 => "nd",
        (3, r) if r != 13 => "rd",
        _ => "th",
    }
}

/// A time as text, without float noise.
fn seconds(t: f64) -> String {
    let s = format!("{t:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

/// The rows of `tracks` at the times `T + n dt`, `T` the time of frame `anchor` (default: the
/// last frame of the file). See the module documentation.
pub fn resample(tracks: &Tracks, clock: Clock, dt: f64, anchor: Option<i64>) -> Result<Resampled> {
    let fail = |reason: String| Error::Tracks {
        file: tracks.name.clone(),
        reason,
    };
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::invalid("dt", format!("must be positive, got {dt}")));
    }
    if let Clock::Fps(fps) = clock {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Error::invalid(
                "fps",
                format!("must be a positive number of frames per second, got {fps}"),
            ));
        }
    }
    let time_of = |p: &TrackPoint| -> Result<f64> {
        match clock {
            Clock::Fps(fps) => Ok(p.frame as f64 / fps),
            Clock::Timestamps => p.timestamp.ok_or_else(|| {
                fail(format!(
                    "frame {}, agent {}: no timestamp (the file has no `timestamp` column)",
                    p.frame, p.agent_id
                ))
            }),
        }
    };

    // Every agent's rows in time order.
    let mut by_agent: BTreeMap<&AgentId, Vec<(f64, &TrackPoint)>> = BTreeMap::new();
    for p in &tracks.points {
        by_agent
            .entry(&p.agent_id)
            .or_default()
            .push((time_of(p)?, p));
    }
    let mut steps: HashMap<i64, usize> = HashMap::new();
    for (agent, rows) in by_agent.iter_mut() {
        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
        for pair in rows.windows(2) {
            let gap = pair[1].0 - pair[0].0;
            if gap < TIME_EPS {
                return Err(fail(format!(
                    "agent {agent} has two rows at {} s (frames {} and {})",
                    seconds(pair[0].0),
                    pair[0].1.frame,
                    pair[1].1.frame
                )));
            }
            *steps.entry((gap / TIME_EPS).round() as i64).or_default() += 1;
        }
    }
    // The file's step: the most common gap between an agent's consecutive rows (ties to the
    // smaller gap).
    let step = steps
        .into_iter()
        .max_by_key(|&(gap, n)| (n, std::cmp::Reverse(gap)))
        .map(|(gap, _)| gap as f64 * TIME_EPS);
    if let Some(step) = step {
        if step > dt + TIME_EPS {
            let detail = match clock {
                Clock::Fps(fps) => format!(
                    " (a step of {} frame ids at {fps} fps)",
                    seconds(step * fps)
                ),
                Clock::Timestamps => String::new(),
            };
            return Err(fail(format!(
                "an agent's rows are {} s apart{detail}, more than the model's step of {dt} s: \
                 resampling would invent positions between them (check the frame rate)",
                seconds(step)
            )));
        }
    }

    // The input's frame id as a function of time.
    let (rate, offset) = match clock {
        Clock::Fps(fps) => (fps, 0.0),
        Clock::Timestamps => frame_clock(&by_agent, dt),
    };
    let anchor_time = match anchor {
        None => by_agent
            .values()
            .filter_map(|rows| rows.last().map(|r| r.0))
            .fold(f64::NEG_INFINITY, f64::max),
        Some(frame) => {
            let k = tracks
                .frame_index(frame)
                .ok_or_else(|| fail(format!("frame {frame} does not occur in the file")))?;
            time_of(&tracks.frame_points(k)[0])?
        }
    };

    let mut rows = Vec::new();
    // The sample time of each resampled frame id.
    let mut time_of_frame: BTreeMap<i64, f64> = BTreeMap::new();
    let (mut exact, mut interpolated) = (0, 0);
    for rows_of in by_agent.values() {
        let (first, last) = (rows_of[0].0, rows_of[rows_of.len() - 1].0);
        let n0 = ((first - anchor_time) / dt - TIME_EPS / dt).ceil() as i64;
        let n1 = ((last - anchor_time) / dt + TIME_EPS / dt).floor() as i64;
        for n in n0..=n1 {
            let t = anchor_time + n as f64 * dt;
            // The first row at or after t.
            let i = rows_of.partition_point(|r| r.0 < t - TIME_EPS);
            let (x, y, nearest) = if i < rows_of.len() && (rows_of[i].0 - t).abs() <= TIME_EPS {
                exact += 1;
                let p = rows_of[i].1;
                (p.x, p.y, p)
            } else if i > 0 && i < rows_of.len() && rows_of[i].0 - rows_of[i - 1].0 <= dt + TIME_EPS
            {
                interpolated += 1;
                let ((ta, a), (tb, b)) = (rows_of[i - 1], rows_of[i]);
                let w = (t - ta) / (tb - ta);
                let near = if w < 0.5 { a } else { b };
                (a.x + w * (b.x - a.x), a.y + w * (b.y - a.y), near)
            } else {
                continue;
            };
            let exact_frame = offset + rate * t;
            let frame = exact_frame.round();
            if frame.abs() > super::tracks::MAX_ABS_ID {
                return Err(fail(format!(
                    "frame id {frame} at {} s is out of range",
                    seconds(t)
                )));
            }
            let frame = frame as i64;
            let at = *time_of_frame.entry(frame).or_insert(t);
            if (at - t).abs() > TIME_EPS {
                return Err(fail(format!(
                    "the frame ids do not advance with the time: {} s and {} s both fall on \
                     frame {frame}",
                    seconds(at),
                    seconds(t)
                )));
            }
            rows.push((
                rows.len(),
                TrackPoint {
                    frame,
                    agent_id: nearest.agent_id.clone(),
                    x,
                    y,
                    width: nearest.width,
                    kind: nearest.kind.clone(),
                    timestamp: matches!(clock, Clock::Timestamps).then_some(t),
                },
            ));
        }
    }
    if rows.is_empty() {
        return Err(fail("no row falls on the model's step".into()));
    }
    let tracks = Tracks::from_rows(&tracks.name, rows)?;
    let times: Vec<f64> = tracks.frames.iter().map(|f| time_of_frame[f]).collect();
    let anchor = tracks.frames[times
        .iter()
        .position(|&t| (t - anchor_time).abs() <= TIME_EPS)
        .expect("the anchor frame's rows are samples")];
    Ok(Resampled {
        tracks,
        times,
        dt,
        clock,
        anchor,
        anchor_time,
        exact,
        interpolated,
        rate,
        offset,
    })
}

/// `(rate, offset)` with frame id ≈ `offset + rate * time`, fitted by least squares to the
/// rows' (time, frame) pairs; one frame alone is taken to advance one id a step.
fn frame_clock(by_agent: &BTreeMap<&AgentId, Vec<(f64, &TrackPoint)>>, dt: f64) -> (f64, f64) {
    let pairs: Vec<(f64, f64)> = by_agent
        .values()
        .flatten()
        .map(|&(t, p)| (t, p.frame as f64))
        .collect();
    let n = pairs.len() as f64;
    let mt = pairs.iter().map(|p| p.0).sum::<f64>() / n;
    let mf = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let stt: f64 = pairs.iter().map(|p| (p.0 - mt).powi(2)).sum();
    let stf: f64 = pairs.iter().map(|p| (p.0 - mt) * (p.1 - mf)).sum();
    let rate = if stt > 0.0 { stf / stt } else { 1.0 / dt };
    (rate, mf - rate * mt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::parse_tracks;

    fn id(n: i64) -> AgentId {
        AgentId::Number(n)
    }

    /// Two agents moving at 1 m/s along x and y, one row every `1 / fps` s, frame ids from 0.
    fn scene(fps: f64, seconds: f64) -> Tracks {
        let mut text = String::new();
        let n = (seconds * fps).round() as i64;
        for f in 0..=n {
            let t = f as f64 / fps;
            text += &format!("{f} 1 {t} 0\n{f} 2 0 {}\n", 2.0 * t);
        }
        parse_tracks(&text, "s").unwrap()
    }

    #[test]
    fn a_whole_number_of_frames_takes_every_kth() {
        let r = resample(&scene(10.0, 4.0), Clock::Fps(10.0), 0.4, None).unwrap();
        assert_eq!(r.interpolated, 0);
        assert_eq!(r.tracks.frames, (0..=10).map(|k| k * 4).collect::<Vec<_>>());
        assert_eq!(r.tracks.point(10, &id(1)).unwrap().x, 4.0);
        assert!(r.describe().contains("every 4th frame"), "{}", r.describe());
        let next = r.following(2);
        assert!((next[0].0 - 44.0).abs() < 1e-9 && (next[1].1 - 4.8).abs() < 1e-9);
    }

    #[test]
    fn other_rates_are_interpolated_on_the_anchor() {
        // 12 fps: 0.4 s is 4.8 frames. The last frame (48, 4 s) is a sample.
        let r = resample(&scene(12.0, 4.0), Clock::Fps(12.0), 0.4, None).unwrap();
        assert!(r.interpolated > 0);
        let k = r.tracks.frames.len() - 1;
        assert_eq!(r.tracks.frames[k], 48);
        assert!((r.clock_of(r.tracks.frames[k - 1]).unwrap().0 - 43.2).abs() < 1e-9);
        assert_eq!(r.tracks.frames[k - 1], 43);
        // Linear motion is reproduced exactly.
        for (j, &f) in r.tracks.frames.iter().enumerate() {
            let p = r.tracks.point(j, &id(2)).unwrap();
            assert!((p.y - 2.0 * r.times[j]).abs() < 1e-9, "frame {f}");
        }
        assert!(r.describe().contains("interpolated linearly"));
    }

    #[test]
    fn anchor_frames_are_samples() {
        let r = resample(&scene(10.0, 4.0), Clock::Fps(10.0), 0.4, Some(22)).unwrap();
        assert!(r.tracks.frame_index(22).is_some());
        assert_eq!(r.anchor, 22);
        assert!((r.following(1)[0].0 - 26.0).abs() < 1e-9);
        assert!(r.tracks.frame_index(18).is_some() && r.tracks.frame_index(40).is_none());
        let e = resample(&scene(10.0, 1.0), Clock::Fps(10.0), 0.4, Some(99)).unwrap_err();
        assert_eq!(e.to_string(), "s: frame 99 does not occur in the file");
    }

    #[test]
    fn coarser_files_and_bad_rates_are_refused() {
        // 2 Hz rows (0.5 s apart) for a 0.4 s model.
        let e = resample(&scene(2.0, 4.0), Clock::Fps(2.0), 0.4, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("0.5 s apart (a step of 1 frame ids at 2 fps)"),
            "{e}"
        );
        assert!(e.contains("model's step of 0.4 s"), "{e}");
        assert!(resample(&scene(10.0, 1.0), Clock::Fps(0.0), 0.4, None).is_err());
        assert!(resample(&scene(10.0, 1.0), Clock::Fps(f64::NAN), 0.4, None).is_err());
    }

    #[test]
    fn holes_longer_than_a_step_are_not_filled() {
        // Agent 1 misses 1.0-2.0 s of a 10 Hz file.
        let mut text = String::new();
        for f in 0..=40 {
            if !(11..20).contains(&f) {
                text += &format!("{f} 1 {} 0\n", f as f64 / 10.0);
            }
            text += &format!("{f} 2 0 0\n");
        }
        let t = parse_tracks(&text, "h").unwrap();
        let r = resample(&t, Clock::Fps(10.0), 0.4, None).unwrap();
        let has = |f: i64| {
            let k = r.tracks.frame_index(f).unwrap();
            r.tracks.point(k, &id(1)).is_some()
        };
        assert!(has(8) && !has(12) && !has(16) && has(20));
    }

    #[test]
    fn timestamps_keep_the_input_clock() {
        let mut text = String::from("frame,agent_id,x,y,timestamp\n");
        for f in 0..=30 {
            let t = 100.0 + f as f64 * 0.1;
            text += &format!("{},ped_a,{},0,{t}\n", 1000 + f, f as f64 * 0.1);
        }
        let t = parse_tracks(&text, "ts").unwrap();
        let r = resample(&t, Clock::Timestamps, 0.4, None).unwrap();
        assert_eq!(r.interpolated, 0);
        assert_eq!(*r.tracks.frames.last().unwrap(), 1030);
        assert_eq!(r.tracks.frames[r.tracks.frames.len() - 2], 1026);
        let next = r.following(1)[0];
        assert!((next.0 - 1034.0).abs() < 1e-6 && (next.1 - 103.4).abs() < 1e-6);
        let e = resample(&scene(10.0, 1.0), Clock::Timestamps, 0.4, None).unwrap_err();
        assert!(e.to_string().contains("no timestamp"), "{e}");
    }
}
