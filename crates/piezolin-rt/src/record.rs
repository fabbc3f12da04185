//! Every tick's record, carried off the real-time path by a wait-free SPSC ring (`rtrb`) to a
//! writer thread, which keeps the rows in memory, streams them to a rows file as they arrive,
//! or only counts them ([`Sink`]). Streamed, a run of any length needs no memory for its
//! record, and a daemon killed outright leaves every row flushed so far (at most a few ms old).
//!
//! Rows file: a header — [`FILE_MAGIC`], the header's length in bytes as a little-endian `u64`
//! (a multiple of 64), UTF-8 metadata (the caller's, e.g. JSON), zero padding — then one
//! [`ROW_BYTES`]-byte little-endian [`Row`] per tick ([`Row::to_le_bytes`]).

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// One tick.
/// # Example
/// ```
/// use piezolin_rt::{flags, Row};
///
/// let row = Row { index: 1, code: -2, flags: flags::CLIPPED, y_tick: -1, ..Row::default() };
/// let b = row.to_le_bytes();
/// assert_eq!(b[0..8], [1, 0, 0, 0, 0, 0, 0, 0]); // index
/// assert_eq!(b[48..56], [0xFF; 8]); // y_tick = −1
/// assert_eq!(b[56..59], [0xFE, 0xFF, 1]); // code = −2, flags
/// assert_eq!(Row::from_le_bytes(&b), row);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Row {
    /// Tick number since start (continuous, skipped ticks included).
    pub index: u64,
    /// Deadline [ns, `CLOCK_MONOTONIC`].
    pub deadline_ns: u64,
    /// When the setpoint frame had been handed to the bus [ns]; 0 for skipped ticks.
    pub send_ns: u64,
    /// Reference [µm, or V in voltage mode]; for a skipped tick, the sample it should have sent;
    /// NaN during the safe-stop ramp.
    pub yr: f64,
    /// Voltage sent [V].
    pub u_v: f64,
    /// DAC code sent (for a skipped tick: the code the actuator held).
    pub code: i16,
    /// The latest measured displacement [µm] when the tick closed (NaN if none yet).
    pub y_um: f64,
    /// The tick whose voltage that measurement answers (−1: none yet).
    pub y_tick: i64,
    /// `pipeline::flags` and [`reading_flags`] bits ([`all_flags`]).
    pub flags: u8,
}

/// Bits of a row's `flags` about the measurement it carries (the bits from 1 to 16 are the
/// pipeline's, [`crate::flags`]). The report leaves a reading with any of them out.
pub mod reading_flags {
    /// The tick the reading answers cannot be known (its sequence number was never sent, or
    /// belongs to a setpoint older than the daemon's history): `y_tick` is −1.
    pub const UNKNOWN_TICK: u8 = 32;
    /// The sensor reported the end of its range (±2³¹ nm on the wire), not a displacement.
    pub const OUT_OF_RANGE: u8 = 64;
    /// Every reading flag.
    pub const MASK: u8 = UNKNOWN_TICK | OUT_OF_RANGE;
    /// Every reading flag by name.
    pub const ALL: [(&str, u8); 2] = [("Y_UNKNOWN_TICK", UNKNOWN_TICK), ("Y_OUT_OF_RANGE", OUT_OF_RANGE)];
}

/// A displacement reading as it enters the loop: the value, the tick whose voltage it
/// answers and the [`reading_flags`] that say whether it can be trusted. The links decide
/// the tick and the flags; the loop records them with every row the reading closes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The displacement [µm]; NaN: no reading.
    pub y_um: f64,
    /// The tick whose voltage it answers (−1: none, or it cannot be known).
    pub tick: i64,
    /// Its [`reading_flags`] (other bits are ignored).
    pub flags: u8,
}

impl Reading {
    /// No reading (yet): the loop keeps the previous one.
    pub const NONE: Self = Self { y_um: f64::NAN, tick: -1, flags: 0 };

    /// A trusted reading of `y_um` [µm] answering tick `tick`.
    pub const fn at(y_um: f64, tick: i64) -> Self {
        Self { y_um, tick, flags: 0 }
    }
}

/// Every bit of a row's `flags` by name: the pipeline's and the reading's.
pub fn all_flags() -> impl Iterator<Item = (&'static str, u8)> {
    crate::flags::ALL.into_iter().chain(reading_flags::ALL)
}

/// First bytes of a rows file.
pub const FILE_MAGIC: &[u8; 16] = b"piezolin rows 1\n";
/// Bytes per row in a rows file.
pub const ROW_BYTES: usize = 64;

/// One column of a stored row: its name, numpy dtype string and byte offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// Column name, as the record's `.npz` names it (e.g. `"u_v"`).
    pub name: &'static str,
    /// numpy dtype string, little-endian (e.g. `"<f8"`, `"<i2"`).
    pub dtype: &'static str,
    /// Byte offset of the column within a [`ROW_BYTES`]-byte row.
    pub offset: usize,
}

const fn field(name: &'static str, dtype: &'static str, offset: usize) -> Field {
    Field { name, dtype, offset }
}

/// The columns of a stored row, in order ([`Row::to_le_bytes`] writes them here; the bytes
/// from 59 to 63 are zero). `reference` is [`Row::yr`]: µm, or V in voltage mode.
pub const FIELDS: [Field; 9] = [
    field("index", "<u8", 0),
    field("deadline_ns", "<u8", 8),
    field("send_ns", "<u8", 16),
    field("reference", "<f8", 24),
    field("u_v", "<f8", 32),
    field("y_um", "<f8", 40),
    field("y_tick", "<i8", 48),
    field("code", "<i2", 56),
    field("flags", "u1", 58),
];

impl Row {
    /// The row as stored in a rows file, laid out as [`FIELDS`] says; little-endian.
    pub fn to_le_bytes(&self) -> [u8; ROW_BYTES] {
        let mut b = [0u8; ROW_BYTES];
        b[0..8].copy_from_slice(&self.index.to_le_bytes());
        b[8..16].copy_from_slice(&self.deadline_ns.to_le_bytes());
        b[16..24].copy_from_slice(&self.send_ns.to_le_bytes());
        b[24..32].copy_from_slice(&self.yr.to_le_bytes());
        b[32..40].copy_from_slice(&self.u_v.to_le_bytes());
        b[40..48].copy_from_slice(&self.y_um.to_le_bytes());
        b[48..56].copy_from_slice(&self.y_tick.to_le_bytes());
        b[56..58].copy_from_slice(&self.code.to_le_bytes());
        b[58] = self.flags;
        b
    }

    /// The inverse of [`Row::to_le_bytes`].
    pub fn from_le_bytes(b: &[u8; ROW_BYTES]) -> Self {
        let u = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
        Self {
            index: u(0),
            deadline_ns: u(8),
            send_ns: u(16),
            yr: f64::from_bits(u(24)),
            u_v: f64::from_bits(u(32)),
            y_um: f64::from_bits(u(40)),
            y_tick: u(48).cast_signed(),
            code: i16::from_le_bytes([b[56], b[57]]),
            flags: b[58],
        }
    }
}

/// Where the writer puts the rows.
/// # Example
/// ```
/// use piezolin_rt::record::{channel, Row, Sink};
///
/// let (mut recorder, writer) = channel(16, Sink::Discard);
/// recorder.push(Row::default());
/// recorder.push(Row::default());
/// let done = writer.finish();
/// assert_eq!((done.count, done.rows.len()), (2, 0)); // counted, not kept
/// ```
pub enum Sink {
    /// Kept in memory, returned by [`Writer::finish`].
    Memory,
    /// Streamed to a rows file (see the module docs), flushed after every batch.
    File(File),
    /// Counted only.
    Discard,
}

impl Sink {
    /// Creates (or truncates) the rows file at `path` and writes its header with `metadata`.
    ///
    /// # Errors
    /// If the file cannot be created or written.
    pub fn create_file(path: &Path, metadata: &str) -> io::Result<Self> {
        let mut f = File::create(path)?;
        let len = (FILE_MAGIC.len() + 8 + metadata.len()).div_ceil(64) * 64;
        let mut header = Vec::with_capacity(len);
        header.extend_from_slice(FILE_MAGIC);
        header.extend_from_slice(&(len as u64).to_le_bytes());
        header.extend_from_slice(metadata.as_bytes());
        header.resize(len, 0);
        f.write_all(&header)?;
        f.flush()?;
        Ok(Self::File(f))
    }
}

/// The real-time end: pushing never blocks or allocates; a full ring counts an overflow.
/// # Example
/// ```
/// use piezolin_rt::record::{channel, Row, Sink};
///
/// let (mut recorder, writer) = channel(256, Sink::Memory);
/// for i in 0..200 {
///     recorder.push(Row { index: i, ..Row::default() }); // never blocks
/// }
/// assert_eq!(recorder.overflow(), 0); // 200 rows fit the 256-row ring
/// let done = writer.finish(); // drains the ring, joins the writer thread
/// assert_eq!((done.count, done.lost, done.error), (200, 0, None));
/// assert!(done.rows.iter().enumerate().all(|(i, r)| r.index == i as u64));
/// ```
pub struct Recorder {
    producer: rtrb::Producer<Row>,
    overflow: u64,
}

impl Recorder {
    /// Queues `row` for the writer; a full ring drops it and counts an overflow.
    #[inline]
    pub fn push(&mut self, row: Row) {
        if self.producer.push(row).is_err() {
            self.overflow += 1;
        }
    }

    /// Queues `rows` (a tick's, one per axis) for the writer, all of them or, when the ring
    /// cannot take them all, none (each counted as an overflow): the rows of a tick stay
    /// together, so a reader that takes them `rows.len()` at a time never misplaces one.
    #[inline]
    pub fn push_all(&mut self, rows: &[Row]) {
        if self.producer.slots() < rows.len() {
            self.overflow += rows.len() as u64;
            return;
        }
        for &row in rows {
            // Cannot fail: only this producer fills the ring, and there was room for all.
            let _ = self.producer.push(row);
        }
    }

    /// Rows lost because the ring was full (a failure to report, never silent).
    pub fn overflow(&self) -> u64 {
        self.overflow
    }
}

/// What the writer did, when it is finished.
/// See [`Recorder`] for an example.
#[derive(Debug, Default)]
pub struct Finished {
    /// The rows ([`Sink::Memory`] only; empty otherwise).
    pub rows: Vec<Row>,
    /// Rows stored (in memory or in the file) or, for [`Sink::Discard`], counted.
    pub count: u64,
    /// Rows that could not be stored after a write error.
    pub lost: u64,
    /// The first write error, if any.
    pub error: Option<String>,
}

struct Shared {
    stop: AtomicBool,
    count: AtomicU64,
    lost: AtomicU64,
}

/// The writer end: a thread draining the ring into the sink.
/// See [`Recorder`] for an example.
pub struct Writer {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Finished>>,
}

impl Writer {
    /// Drains what is left in the ring, stops the writer thread and says what it stored.
    pub fn finish(mut self) -> Finished {
        self.shared.stop.store(true, Ordering::Release);
        self.thread.take().and_then(|t| t.join().ok()).unwrap_or_default()
    }

    /// Rows stored so far.
    pub fn len(&self) -> u64 {
        self.shared.count.load(Ordering::Acquire)
    }

    /// Rows lost so far to a write error (0 while the sink works).
    pub fn lost(&self) -> u64 {
        self.shared.lost.load(Ordering::Acquire)
    }

    /// Whether no row has been stored yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The writer thread's side of a sink.
enum Store {
    Memory(Vec<Row>),
    File(BufWriter<File>),
    Count,
    /// A write failed: nothing more is stored.
    Failed,
}

struct State {
    store: Store,
    count: u64,
    lost: u64,
    error: Option<String>,
}

impl State {
    fn put(&mut self, rows: &[Row]) {
        let failed = match &mut self.store {
            Store::Memory(v) => {
                v.extend_from_slice(rows);
                None
            }
            Store::File(f) => rows
                .iter()
                .enumerate()
                .find_map(|(i, r)| f.write_all(&r.to_le_bytes()).err().map(|e| (e, rows.len() - i))),
            Store::Count => None,
            Store::Failed => {
                self.lost += rows.len() as u64;
                return;
            }
        };
        self.count += rows.len() as u64;
        if let Some((e, unstored)) = failed {
            self.count -= unstored as u64;
            self.lost += unstored as u64;
            self.fail(&e);
        }
    }

    fn flush(&mut self) {
        if let Store::File(f) = &mut self.store {
            if let Err(e) = f.flush() {
                self.fail(&e);
            }
        }
    }

    /// A write failed: what was not yet on disk is lost, and so is everything after it.
    fn fail(&mut self, e: &io::Error) {
        if let Store::File(f) = std::mem::replace(&mut self.store, Store::Failed) {
            let unwritten = f.buffer().len().div_ceil(ROW_BYTES) as u64;
            self.count = self.count.saturating_sub(unwritten);
            self.lost += unwritten;
            self.error.get_or_insert_with(|| format!("record write failed: {e}"));
            // Dropping the BufWriter would retry the write; the file is given up instead.
            drop(f.into_parts());
        }
    }

    fn finished(self) -> Finished {
        let rows = if let Store::Memory(v) = self.store { v } else { Vec::new() };
        Finished { rows, count: self.count, lost: self.lost, error: self.error }
    }
}

/// A ring of `capacity` rows with its writer thread storing into `sink`.
pub fn channel(capacity: usize, sink: Sink) -> (Recorder, Writer) {
    let (producer, mut consumer) = rtrb::RingBuffer::<Row>::new(capacity);
    let shared = Arc::new(Shared { stop: AtomicBool::new(false), count: AtomicU64::new(0), lost: AtomicU64::new(0) });
    let store = match sink {
        Sink::Memory => Store::Memory(Vec::with_capacity(capacity)),
        Sink::File(f) => Store::File(BufWriter::with_capacity(1 << 16, f)),
        Sink::Discard => Store::Count,
    };
    let mut state = State { store, count: 0, lost: 0, error: None };
    let s = shared.clone();
    let thread = std::thread::Builder::new()
        .name("piezolin-record".into())
        .spawn(move || loop {
            let done = s.stop.load(Ordering::Acquire);
            let n = consumer.slots();
            if n > 0 {
                if let Ok(chunk) = consumer.read_chunk(n) {
                    let (a, b) = chunk.as_slices();
                    state.put(a);
                    state.put(b);
                    chunk.commit_all();
                    state.flush();
                    s.count.store(state.count, Ordering::Release);
                    s.lost.store(state.lost, Ordering::Release);
                }
            } else if done {
                break state.finished();
            } else {
                std::thread::sleep(Duration::from_millis(2));
            }
        })
        .expect("spawn the record writer");
    (Recorder { producer, overflow: 0 }, Writer { shared, thread: Some(thread) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_ring_drops_whole_ticks_so_every_row_stays_with_its_axis() {
        // A ring of 5 rows nobody drains: two ticks of two axes fit (4 rows); the third tick's
        // two rows do not fit the one slot left and are dropped together.
        let (producer, mut consumer) = rtrb::RingBuffer::new(5);
        let mut recorder = Recorder { producer, overflow: 0 };
        for k in 0..3 {
            recorder.push_all(&[
                Row { index: k, u_v: 1.0, ..Row::default() },
                Row { index: k, u_v: 2.0, ..Row::default() },
            ]);
        }
        assert_eq!(recorder.overflow(), 2, "the third tick's rows, both");
        let got: Vec<(u64, f64)> = std::iter::from_fn(|| consumer.pop().ok()).map(|r| (r.index, r.u_v)).collect();
        assert_eq!(got, [(0, 1.0), (0, 2.0), (1, 1.0), (1, 2.0)]);
    }

    use std::time::Instant;

    #[test]
    fn every_flag_has_its_own_bit() {
        let bits: Vec<u8> = all_flags().map(|(_, b)| b).collect();
        assert_eq!(bits, [1, 2, 4, 8, 16, 32, 64]);
        let names: Vec<&str> = all_flags().map(|(n, _)| n).collect();
        assert_eq!(names[5..], ["Y_UNKNOWN_TICK", "Y_OUT_OF_RANGE"]);
    }

    fn row(i: u64) -> Row {
        Row {
            index: i,
            deadline_ns: 1_000_000 * i,
            send_ns: 1_000_000 * i + 7,
            yr: -1.5 * i as f64,
            u_v: 0.25 * i as f64,
            code: -(i as i16),
            // NaN (no reading yet) on every third row, a value on the others.
            y_um: if i.is_multiple_of(3) { f64::NAN } else { 0.001 * i as f64 - 2.0 },
            y_tick: i.cast_signed() - 1,
            flags: (i % 32) as u8,
        }
    }

    /// Pushes `row`, offering it again while the ring is full (the writer drains it in its own
    /// time): every row arrives however the writer thread is scheduled.
    fn push_until_taken(rec: &mut Recorder, row: Row) {
        loop {
            let before = rec.overflow();
            rec.push(row);
            if rec.overflow() == before {
                return;
            }
            std::thread::yield_now();
        }
    }

    /// Waits until `done()` holds, failing after a bound no preempted machine reaches.
    fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
        let end = Instant::now() + Duration::from_secs(60);
        while !done() {
            assert!(Instant::now() < end, "{what}: not within 60 s");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn every_row_arrives_in_order() {
        // A small ring that wraps about a hundred times: order survives the wrap-around.
        let (mut rec, w) = channel(1024, Sink::Memory);
        for i in 0..100_000u64 {
            push_until_taken(&mut rec, Row { index: i, ..Row::default() });
        }
        let out = w.finish();
        assert_eq!((out.rows.len(), out.count, out.lost), (100_000, 100_000, 0));
        assert!(out.rows.iter().enumerate().all(|(i, r)| r.index == i as u64));
    }

    #[test]
    fn overflow_is_counted() {
        let (mut rec, w) = channel(16, Sink::Memory);
        for i in 0..100_000u64 {
            rec.push(Row { index: i, ..Row::default() });
        }
        let out = w.finish();
        assert_eq!(out.rows.len() as u64 + rec.overflow(), 100_000);
        assert!(rec.overflow() > 0);
    }

    #[test]
    fn row_bytes_round_trip() {
        for i in [0, 1, 77, 40_000] {
            let r = row(i);
            let back = Row::from_le_bytes(&r.to_le_bytes());
            // Field by field: a field both directions skipped would still give equal bytes.
            assert_eq!((back.index, back.deadline_ns, back.send_ns), (i, r.deadline_ns, r.send_ns));
            assert_eq!((back.yr, back.u_v), (r.yr, r.u_v));
            assert_eq!((back.code, back.y_tick, back.flags), (r.code, r.y_tick, r.flags));
            assert_eq!(back.y_um.to_bits(), r.y_um.to_bits(), "y_um (NaN or a value) bit for bit");
        }
        assert!(row(0).y_um.is_nan() && row(77).y_um.is_finite(), "both kinds of y_um above");
    }

    #[test]
    fn file_sink_streams_every_row_before_finish() {
        let path = std::env::temp_dir().join(format!("piezolin-rows-test-{}", std::process::id()));
        let meta = r#"{"rate_hz": 1000}"#;
        let (mut rec, w) = channel(256, Sink::create_file(&path, meta).unwrap());
        for i in 0..10_000u64 {
            // A full ring drops the row (counted); here every row must arrive.
            push_until_taken(&mut rec, row(i));
        }
        // The writer counts a batch once it is flushed: then it is on disk while the run goes
        // on (a killed daemon leaves it).
        wait_for("the writer stores 10 000 rows", || w.len() == 10_000);
        let header = 64u64;
        assert_eq!(std::fs::metadata(&path).unwrap().len(), header + 10_000 * ROW_BYTES as u64);
        let out = w.finish();
        assert_eq!((out.count, out.lost, out.rows.len(), out.error), (10_000, 0, 0, None));
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(&bytes[..16], FILE_MAGIC);
        assert_eq!(u64::from_le_bytes(bytes[16..24].try_into().unwrap()), header);
        assert_eq!(&bytes[24..24 + meta.len()], meta.as_bytes());
        for (i, chunk) in bytes[64..].chunks_exact(ROW_BYTES).enumerate() {
            assert_eq!(chunk, row(i as u64).to_le_bytes());
        }
    }

    #[test]
    fn a_failing_file_loses_rows_counted_with_the_error() {
        // A pipe whose reading end is closed fails every write (EPIPE; the Rust runtime
        // ignores SIGPIPE), on every Unix, as a full disk would.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let f = File::from(std::os::fd::OwnedFd::from(writer));
        // More rows than the write buffer holds: the failure comes from a row's write.
        let (mut rec, w) = channel(4096, Sink::File(f));
        for i in 0..3000 {
            rec.push(row(i));
        }
        assert_eq!(rec.overflow(), 0);
        wait_for("the writer reports 3000 rows lost", || w.lost() == 3000);
        assert_eq!(w.len(), 0, "the loss is visible while the writer runs, nothing counted stored");
        let out = w.finish();
        assert_eq!((out.count, out.lost), (0, 3000));
        let err = out.error.unwrap();
        assert!(err.starts_with("record write failed: ") && err.contains("Broken pipe"), "{err}");
    }

    #[test]
    fn discard_counts() {
        let (mut rec, w) = channel(64, Sink::Discard);
        for i in 0..50 {
            rec.push(row(i));
        }
        let out = w.finish();
        assert_eq!((out.count, out.rows.len()), (50, 0));
    }

    #[test]
    fn fields_say_where_to_le_bytes_puts_each_value() {
        let r = Row {
            index: 3,
            deadline_ns: 5,
            send_ns: 7,
            yr: -1.5,
            u_v: 2.25,
            code: -9,
            y_um: 4.5,
            y_tick: -1,
            flags: 0x11,
        };
        let b = r.to_le_bytes();
        let at = |name: &str| FIELDS.iter().find(|f| f.name == name).expect(name);
        let bytes = |name: &str, n: usize| b[at(name).offset..at(name).offset + n].to_vec();
        assert_eq!(bytes("index", 8), 3u64.to_le_bytes());
        assert_eq!(bytes("deadline_ns", 8), 5u64.to_le_bytes());
        assert_eq!(bytes("send_ns", 8), 7u64.to_le_bytes());
        assert_eq!(bytes("reference", 8), (-1.5f64).to_le_bytes());
        assert_eq!(bytes("u_v", 8), 2.25f64.to_le_bytes());
        assert_eq!(bytes("y_um", 8), 4.5f64.to_le_bytes());
        assert_eq!(bytes("y_tick", 8), (-1i64).to_le_bytes());
        assert_eq!(bytes("code", 2), (-9i16).to_le_bytes());
        assert_eq!(bytes("flags", 1), [0x11]);
        let size = |d: &str| d[d.len() - 1..].parse::<usize>().unwrap();
        let end = FIELDS.iter().map(|f| f.offset + size(f.dtype)).max().unwrap();
        assert!(end <= ROW_BYTES && b[end..].iter().all(|&x| x == 0), "padding after the last field is zero");
    }
}
