//! Where poses go: one JSON line per frame to stdout, a file or UDP.
//!
//! Lines are formatted into a fixed stack buffer ([`JsonLine`]), so sending allocates
//! nothing. No sink ever blocks the loop: stream sinks hand lines to a writer thread through a
//! bounded queue and drop when it is full; the UDP sink uses a non-blocking socket and drops
//! when the kernel would block. Drops and failures are counted in [`SinkStats`].

use std::fmt::Write as _;
use std::io::{self, BufWriter, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};

use crate::processor::{PoseRecord, PoseStatus};

/// Longest JSON line; a record needs at most about 300 bytes.
pub const JSON_LINE_CAPACITY: usize = 512;
/// A formatted record, newline included.
pub type JsonLine = heapless::String<JSON_LINE_CAPACITY>;

/// What became of one record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SinkOutcome {
    /// Handed to the output (queued for the writer thread, or sent as a datagram).
    Sent,
    /// The output was busy; the record was dropped so the loop would not wait.
    Dropped,
    /// The output failed (closed pipe, unreachable address, line too long).
    Failed,
}

/// Counters over a sink's life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SinkStats {
    pub sent: u64,
    pub dropped: u64,
    pub failed: u64,
}

impl SinkStats {
    fn count(&mut self, outcome: SinkOutcome) -> SinkOutcome {
        match outcome {
            SinkOutcome::Sent => self.sent += 1,
            SinkOutcome::Dropped => self.dropped += 1,
            SinkOutcome::Failed => self.failed += 1,
        }
        outcome
    }
}

/// Receives one record per frame. `send` must return promptly and not allocate.
pub trait PoseSink: Send {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome;
    /// Pushes everything accepted so far to the output; waits a bounded time.
    fn flush(&mut self);
    fn stats(&self) -> SinkStats;
}

impl<S: PoseSink + ?Sized> PoseSink for Box<S> {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome {
        (**self).send(record)
    }

    fn flush(&mut self) {
        (**self).flush();
    }

    fn stats(&self) -> SinkStats {
        (**self).stats()
    }
}

/// Writes a JSON number, or `null` for NaN and infinities (JSON has neither). Exponent form
/// outside ordinary magnitudes keeps a wild value from overflowing the line.
fn write_number(out: &mut JsonLine, value: f64) -> std::fmt::Result {
    if !value.is_finite() {
        return out.write_str("null");
    }
    let magnitude = value.abs();
    if value == 0.0 || (1e-6..1e15).contains(&magnitude) {
        write!(out, "{value}")
    } else {
        write!(out, "{value:e}")
    }
}

fn write_array(out: &mut JsonLine, values: &[f64]) -> std::fmt::Result {
    out.write_char('[')?;
    for (i, &value) in values.iter().enumerate() {
        if i > 0 {
            out.write_char(',')?;
        }
        write_number(out, value)?;
    }
    out.write_char(']')
}

/// Formats `record` as one JSON object and a newline:
///
/// `{"sequence":7,"timestamp_ns":123,"status":"localized","qvec":[w,x,y,z],"tvec":[x,y,z],`
/// `"inliers":57,"place":3,"prior":true,"latency_us":41234}`
///
/// `qvec`/`tvec` (world-to-camera, COLMAP convention) are `null` unless the status is
/// `localized`; `place` is `null` when there is none.
pub fn format_json_line(record: &PoseRecord, out: &mut JsonLine) -> std::fmt::Result {
    out.clear();
    write!(
        out,
        "{{\"sequence\":{},\"timestamp_ns\":{},\"status\":\"{}\",\"qvec\":",
        record.sequence,
        record.timestamp_ns,
        record.status.as_str()
    )?;
    let localized = record.status == PoseStatus::Localized;
    if localized {
        write_array(out, &record.qvec)?;
    } else {
        out.write_str("null")?;
    }
    out.write_str(",\"tvec\":")?;
    if localized {
        write_array(out, &record.tvec)?;
    } else {
        out.write_str("null")?;
    }
    write!(out, ",\"inliers\":{},\"place\":", record.inliers)?;
    if record.place == u32::MAX {
        out.write_str("null")?;
    } else {
        write!(out, "{}", record.place)?;
    }
    writeln!(
        out,
        ",\"prior\":{},\"latency_us\":{}}}",
        record.used_prior, record.latency_us
    )
}

/// Where poses go: `stdout`, `file:PATH` or `udp:HOST:PORT`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SinkTarget {
    Stdout,
    File(PathBuf),
    /// `HOST:PORT`, resolved when the sink opens.
    Udp(String),
}

impl std::str::FromStr for SinkTarget {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        if text == "stdout" {
            return Ok(Self::Stdout);
        }
        if let Some(path) = text.strip_prefix("file:") {
            if path.is_empty() {
                return Err("`file:` needs a path, e.g. `file:poses.jsonl`".to_owned());
            }
            return Ok(Self::File(PathBuf::from(path)));
        }
        if let Some(address) = text.strip_prefix("udp:") {
            let port_ok = address.rsplit_once(':').is_some_and(|(host, port)| {
                !host.is_empty() && port.parse::<u16>().is_ok_and(|p| p != 0)
            });
            if !port_ok {
                return Err(format!(
                    "`udp:{address}` needs HOST:PORT, e.g. `udp:192.168.1.10:9000`"
                ));
            }
            return Ok(Self::Udp(address.to_owned()));
        }
        Err(format!(
            "`{text}` is not a sink; use `stdout`, `file:PATH` or `udp:HOST:PORT`"
        ))
    }
}

/// Why a sink could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    #[error("sink file {path}: {source}")]
    File { path: PathBuf, source: io::Error },
    #[error("sink udp:{address}: {source}")]
    Udp { address: String, source: io::Error },
    #[error("sink writer thread: {0}")]
    Thread(io::Error),
}

/// Opens the sink a config names.
pub fn open_sink(target: &SinkTarget) -> Result<Box<dyn PoseSink>, SinkError> {
    Ok(match target {
        SinkTarget::Stdout => Box::new(WriterSink::stdout()?),
        SinkTarget::File(path) => Box::new(WriterSink::file(path)?),
        SinkTarget::Udp(address) => {
            let target = resolve_udp(address)?;
            Box::new(UdpSink::connect(target).map_err(|source| SinkError::Udp {
                address: address.clone(),
                source,
            })?)
        }
    })
}

fn resolve_udp(address: &str) -> Result<SocketAddr, SinkError> {
    use std::net::ToSocketAddrs;
    let mut addresses = address.to_socket_addrs().map_err(|source| SinkError::Udp {
        address: address.to_owned(),
        source,
    })?;
    addresses.next().ok_or_else(|| SinkError::Udp {
        address: address.to_owned(),
        source: io::Error::new(io::ErrorKind::NotFound, "resolves to no address"),
    })
}

// Lines travel by value: boxing them would allocate per record, and the channel's slots are
// preallocated at their full size either way.
#[allow(clippy::large_enum_variant)]
enum WriterMessage {
    Line(JsonLine),
    Flush,
}

/// Lines queued for the writer thread before the sink starts dropping.
pub const WRITER_QUEUE_LINES: usize = 256;
/// Longest `flush` (and drop) waits for a stalled writer.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

/// A byte stream (stdout, a file) written by its own thread, so a slow terminal, a full pipe
/// or a stalled disk costs the loop a dropped line, never a late frame.
#[derive(Debug)]
pub struct WriterSink {
    name: String,
    lines: Option<Sender<WriterMessage>>,
    flushed: Receiver<()>,
    write_failures: Arc<AtomicU64>,
    stats: SinkStats,
    writer: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for WriterMessage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Line(line) => f.debug_tuple("Line").field(&line.as_str()).finish(),
            Self::Flush => f.write_str("Flush"),
        }
    }
}

/// How long an idle writer thread sleeps before looking at its queue again; senders wake it
/// sooner.
const WRITER_IDLE_WAKE: Duration = Duration::from_millis(100);

impl WriterSink {
    fn wake_writer(&self) {
        if let Some(writer) = &self.writer {
            writer.thread().unpark();
        }
    }

    /// JSON lines on standard output.
    pub fn stdout() -> Result<Self, SinkError> {
        Self::spawn("stdout".to_owned(), io::stdout())
    }

    /// JSON lines in a file, created or truncated.
    pub fn file(path: &Path) -> Result<Self, SinkError> {
        let file = std::fs::File::create(path).map_err(|source| SinkError::File {
            path: path.to_path_buf(),
            source,
        })?;
        Self::spawn(path.display().to_string(), file)
    }

    /// JSON lines on any writer; `name` appears in logs.
    pub fn spawn<W: Write + Send + 'static>(name: String, writer: W) -> Result<Self, SinkError> {
        let (lines, queue) = crossbeam_channel::bounded(WRITER_QUEUE_LINES);
        let (flush_done, flushed) = crossbeam_channel::bounded(1);
        let write_failures = Arc::new(AtomicU64::new(0));
        let failures = Arc::clone(&write_failures);
        let thread_name = name.clone();
        let writer = std::thread::Builder::new()
            .name("hfloc-sink".to_owned())
            .spawn(move || write_lines(&thread_name, writer, &queue, &flush_done, &failures))
            .map_err(SinkError::Thread)?;
        Ok(Self {
            name,
            lines: Some(lines),
            flushed,
            write_failures,
            stats: SinkStats::default(),
            writer: Some(writer),
        })
    }
}

fn write_lines<W: Write>(
    name: &str,
    writer: W,
    queue: &Receiver<WriterMessage>,
    flush_done: &Sender<()>,
    failures: &AtomicU64,
) {
    let mut out = BufWriter::with_capacity(64 * 1024, writer);
    let fail = |error: io::Error| {
        if failures.fetch_add(1, Ordering::Relaxed) == 0 {
            log::warn!("sink {name}: write failed ({error}); further failures are only counted");
        }
    };
    loop {
        // Only `try_recv` and `park`: crossbeam's blocking receive allocates the first time a
        // thread waits, and that could happen at any point in a long run. Senders unpark.
        let message = match queue.try_recv() {
            Ok(message) => message,
            Err(TryRecvError::Empty) => {
                std::thread::park_timeout(WRITER_IDLE_WAKE);
                continue;
            }
            Err(TryRecvError::Disconnected) => break,
        };
        match message {
            WriterMessage::Line(line) => {
                if let Err(error) = out.write_all(line.as_bytes()) {
                    fail(error);
                }
                // Flush whenever the queue runs dry, so readers see each pose at once while a
                // burst still goes out in few writes.
                if queue.is_empty()
                    && let Err(error) = out.flush()
                {
                    fail(error);
                }
            }
            WriterMessage::Flush => {
                if let Err(error) = out.flush() {
                    fail(error);
                }
                let _ = flush_done.try_send(());
            }
        }
    }
    if let Err(error) = out.flush() {
        fail(error);
    }
}

impl PoseSink for WriterSink {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome {
        let mut line = JsonLine::new();
        if format_json_line(record, &mut line).is_err() {
            return self.stats.count(SinkOutcome::Failed);
        }
        let Some(lines) = &self.lines else {
            return self.stats.count(SinkOutcome::Failed);
        };
        let outcome = match lines.try_send(WriterMessage::Line(line)) {
            Ok(()) => {
                self.wake_writer();
                SinkOutcome::Sent
            }
            Err(TrySendError::Full(_)) => SinkOutcome::Dropped,
            Err(TrySendError::Disconnected(_)) => SinkOutcome::Failed,
        };
        self.stats.count(outcome)
    }

    fn flush(&mut self) {
        let Some(lines) = &self.lines else { return };
        while self.flushed.try_recv().is_ok() {}
        let started = Instant::now();
        let mut requested = false;
        let mut flushed = false;
        while started.elapsed() < FLUSH_TIMEOUT {
            if !requested {
                requested = lines.try_send(WriterMessage::Flush).is_ok();
            }
            self.wake_writer();
            if requested && self.flushed.try_recv().is_ok() {
                flushed = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if !flushed {
            log::warn!(
                "sink {}: output did not flush within {FLUSH_TIMEOUT:?}",
                self.name
            );
        }
    }

    fn stats(&self) -> SinkStats {
        SinkStats {
            failed: self.stats.failed + self.write_failures.load(Ordering::Relaxed),
            ..self.stats
        }
    }
}

impl Drop for WriterSink {
    /// Lets the writer finish the queue, but never waits on a stalled output for longer than
    /// [`FLUSH_TIMEOUT`]; a writer still stuck then is left to the process exit.
    fn drop(&mut self) {
        drop(self.lines.take());
        self.wake_writer();
        let Some(writer) = self.writer.take() else {
            return;
        };
        let started = Instant::now();
        while !writer.is_finished() && started.elapsed() < FLUSH_TIMEOUT {
            std::thread::sleep(Duration::from_millis(1));
        }
        if writer.is_finished() {
            let _ = writer.join();
        }
    }
}

/// One datagram per record to a fixed address, from a non-blocking socket.
#[derive(Debug)]
pub struct UdpSink {
    socket: UdpSocket,
    target: SocketAddr,
    stats: SinkStats,
}

impl UdpSink {
    /// Binds an ephemeral local port of `target`'s family and connects it to `target`.
    pub fn connect(target: SocketAddr) -> io::Result<Self> {
        let local: SocketAddr = if target.is_ipv4() {
            ([0, 0, 0, 0], 0).into()
        } else {
            ([0u16; 8], 0).into()
        };
        let socket = UdpSocket::bind(local)?;
        socket.connect(target)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket,
            target,
            stats: SinkStats::default(),
        })
    }

    pub fn target(&self) -> SocketAddr {
        self.target
    }
}

impl PoseSink for UdpSink {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome {
        let mut line = JsonLine::new();
        if format_json_line(record, &mut line).is_err() {
            return self.stats.count(SinkOutcome::Failed);
        }
        let outcome = match self.socket.send(line.as_bytes()) {
            Ok(_) => SinkOutcome::Sent,
            Err(error) if error.kind() == io::ErrorKind::WouldBlock => SinkOutcome::Dropped,
            // Connected UDP reports an earlier datagram's ICMP "port unreachable" here; the
            // receiver may come up later, so keep sending.
            Err(error) => {
                if self.stats.failed == 0 {
                    log::warn!(
                        "sink udp:{}: send failed ({error}); further failures are only counted",
                        self.target
                    );
                }
                SinkOutcome::Failed
            }
        };
        self.stats.count(outcome)
    }

    /// Datagrams leave at `send`; nothing is buffered here.
    fn flush(&mut self) {}

    fn stats(&self) -> SinkStats {
        self.stats
    }
}

/// Keeps records in memory, up to a capacity fixed at construction; later records are
/// dropped and counted. For evaluation runs that compare poses afterwards.
#[derive(Debug)]
pub struct MemorySink {
    records: Vec<PoseRecord>,
    stats: SinkStats,
}

impl MemorySink {
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            records: Vec::with_capacity(capacity),
            stats: SinkStats::default(),
        }
    }

    pub fn records(&self) -> &[PoseRecord] {
        &self.records
    }
}

impl PoseSink for MemorySink {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome {
        if self.records.len() == self.records.capacity() {
            return self.stats.count(SinkOutcome::Dropped);
        }
        self.records.push(*record);
        self.stats.count(SinkOutcome::Sent)
    }

    fn flush(&mut self) {}

    fn stats(&self) -> SinkStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sink_strings_parse() {
        assert_eq!(
            "file:/tmp/p.jsonl".parse(),
            Ok(SinkTarget::File(PathBuf::from("/tmp/p.jsonl")))
        );
        assert_eq!(
            "udp:127.0.0.1:9000".parse(),
            Ok(SinkTarget::Udp("127.0.0.1:9000".to_owned()))
        );
        assert_eq!(
            "udp:[::1]:9000".parse(),
            Ok(SinkTarget::Udp("[::1]:9000".to_owned()))
        );
        assert!("file:".parse::<SinkTarget>().is_err());
        assert!("udp:host:0".parse::<SinkTarget>().is_err());
    }

    fn localized_record() -> PoseRecord {
        PoseRecord {
            sequence: 7,
            timestamp_ns: 1_234_567_890,
            status: PoseStatus::Localized,
            qvec: [0.5, -0.5, 0.5, 0.5],
            tvec: [1.25, -2.0, 1e-9],
            inliers: 57,
            place: 3,
            used_prior: true,
            latency_us: 41_234,
        }
    }

    #[test]
    fn localized_record_formats_as_one_json_line() {
        let mut line = JsonLine::new();
        format_json_line(&localized_record(), &mut line).unwrap();
        assert_eq!(
            line.as_str(),
            "{\"sequence\":7,\"timestamp_ns\":1234567890,\"status\":\"localized\",\"qvec\":[0.5,-0.5,0.5,0.5],\
             \"tvec\":[1.25,-2,1e-9],\"inliers\":57,\"place\":3,\"prior\":true,\"latency_us\":41234}\n"
        );
    }

    #[test]
    fn unlocalized_record_has_null_pose_and_place() {
        let record = PoseRecord {
            status: PoseStatus::Skipped,
            place: u32::MAX,
            used_prior: false,
            ..localized_record()
        };
        let mut line = JsonLine::new();
        format_json_line(&record, &mut line).unwrap();
        assert!(
            line.contains("\"status\":\"skipped\",\"qvec\":null,\"tvec\":null"),
            "{line}"
        );
        assert!(line.contains("\"place\":null"), "{line}");
    }

    #[test]
    fn extreme_numbers_stay_valid_json_and_fit_the_line() {
        let record = PoseRecord {
            qvec: [f64::NAN, f64::INFINITY, -1e300, 1e-300],
            tvec: [f64::MAX, f64::MIN, -0.0],
            ..localized_record()
        };
        let mut line = JsonLine::new();
        format_json_line(&record, &mut line).unwrap();
        assert!(
            line.contains("\"qvec\":[null,null,-1e300,1e-300]"),
            "{line}"
        );
        assert!(line.contains("1.7976931348623157e308"), "{line}");
    }

    /// A writer that blocks until the test releases it, like a terminal nobody reads.
    struct StalledWriter(Receiver<()>);

    impl Write for StalledWriter {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            let _ = self.0.recv();
            Ok(buf.len())
        }

        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn stalled_writer_drops_lines_instead_of_blocking() {
        let (release, stalled) = crossbeam_channel::unbounded();
        let mut sink = WriterSink::spawn("stalled".to_owned(), StalledWriter(stalled)).unwrap();
        // The BufWriter absorbs lines until it writes; the writer then blocks on the first write,
        // so past the queue's capacity every send is dropped, and none waits.
        let total = WRITER_QUEUE_LINES as u64 * 2 + 1000;
        for _ in 0..total {
            sink.send(&localized_record());
        }
        let stats = sink.stats();
        assert_eq!(stats.sent + stats.dropped, total);
        assert!(stats.dropped > 0, "{stats:?}");
        drop(release);
    }

    #[derive(Clone, Default)]
    struct SharedBuffer(Arc<std::sync::Mutex<Vec<u8>>>);

    impl Write for SharedBuffer {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }

        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn writer_sink_flush_delivers_every_line() {
        let buffer = SharedBuffer::default();
        let mut sink = WriterSink::spawn("memory".to_owned(), buffer.clone()).unwrap();
        for sequence in 0..10 {
            assert_eq!(
                sink.send(&PoseRecord {
                    sequence,
                    ..localized_record()
                }),
                SinkOutcome::Sent
            );
        }
        sink.flush();
        let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
        assert_eq!(text.lines().count(), 10);
        assert!(text.lines().last().unwrap().starts_with("{\"sequence\":9,"));
    }

    #[test]
    fn file_sink_writes_json_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.jsonl");
        let mut sink = WriterSink::file(&path).unwrap();
        sink.send(&localized_record());
        sink.flush();
        drop(sink);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.starts_with("{\"sequence\":7,") && text.ends_with("}\n"),
            "{text}"
        );
    }

    #[test]
    fn file_sink_in_a_missing_folder_is_refused_with_the_path() {
        let error = WriterSink::file(Path::new("/nonexistent-hfloc-dir/poses.jsonl")).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("/nonexistent-hfloc-dir/poses.jsonl"),
            "{error}"
        );
    }

    #[test]
    fn udp_sink_sends_one_datagram_per_record_to_localhost() {
        let receiver = UdpSocket::bind("127.0.0.1:0").unwrap();
        receiver
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let mut sink = UdpSink::connect(receiver.local_addr().unwrap()).unwrap();
        for sequence in 0..3 {
            assert_eq!(
                sink.send(&PoseRecord {
                    sequence,
                    ..localized_record()
                }),
                SinkOutcome::Sent
            );
        }
        let mut buffer = [0u8; 1024];
        for sequence in 0..3 {
            let length = receiver.recv(&mut buffer).unwrap();
            let text = std::str::from_utf8(&buffer[..length]).unwrap();
            assert!(
                text.starts_with(&format!("{{\"sequence\":{sequence},")),
                "{text}"
            );
            assert!(text.ends_with("}\n"));
        }
        assert_eq!(
            sink.stats(),
            SinkStats {
                sent: 3,
                dropped: 0,
                failed: 0
            }
        );
    }

    #[test]
    fn udp_sink_without_a_listener_counts_failures_and_keeps_going() {
        // Bind then drop a socket to get a local port nobody listens on.
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap();
        let mut sink = UdpSink::connect(port).unwrap();
        for _ in 0..20 {
            sink.send(&localized_record());
            std::thread::sleep(Duration::from_millis(1));
        }
        let stats = sink.stats();
        assert_eq!(stats.sent + stats.dropped + stats.failed, 20);
    }

    #[test]
    fn udp_sink_opens_from_a_config_address() {
        let receiver = UdpSocket::bind("127.0.0.1:0").unwrap();
        let target = SinkTarget::Udp(receiver.local_addr().unwrap().to_string());
        let mut sink = open_sink(&target).unwrap();
        assert_eq!(sink.send(&localized_record()), SinkOutcome::Sent);
    }

    #[test]
    fn memory_sink_drops_past_its_capacity() {
        let mut sink = MemorySink::with_capacity(2);
        for _ in 0..3 {
            sink.send(&localized_record());
        }
        assert_eq!(sink.records().len(), 2);
        assert_eq!(
            sink.stats(),
            SinkStats {
                sent: 2,
                dropped: 1,
                failed: 0
            }
        );
    }
}
