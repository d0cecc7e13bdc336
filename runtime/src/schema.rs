//! The messages of the process graph: what every process agrees on.
//!
//! A message is an iceoryx2 sample with a fixed `#[repr(C)]` [`Header`] (the user header) and
//! a `[u8]` payload of up to four sections, each starting on an 8-byte boundary:
//!
//! 1. `rows` × [`Row`]: per environment, its id, its step, its spaces and lengths;
//! 2. the prompt: `rows` × `prompt_width` elements (UTF-8 bytes of the instruction from the
//!    environment, token ids after perception), padded;
//! 3. the data: `rows` × the elements of `shape`, of `dtype`;
//! 4. the auxiliary data: `rows` × `aux_len` f32 (the inventory tensor of tensor and image
//!    observations).
//!
//! Streams are named by their ends, `coin/<graph>/<stream>/<space>`:
//!
//! | stream | from → to | data per row |
//! |---|---|---|
//! | `obs/<obs space>` | env worker → perception | the observation (text bytes, f32 tensors, RGB u8), inventory in aux |
//! | `emb/<obs space>` | perception → controller | f32 `[L, d]`, or `[L + S, d]` with the S slots' mask in aux for a controller with a pointer; prompt: token ids |
//! | `actemb/<action space>` | controller → action head | f32 `[q, d]` |
//! | `action/<action space>` | action head → env worker | u32 `[1]`, the action id |
//! | `control/down` | launcher → every process | none: kind says it (start, stop) |
//! | `control/up` | every process → launcher | none or the kind's data (ready, stats, progress, done) |
//! | `error/<stream>-<space>` | a receiver → the senders of `<stream>/<space>` | UTF-8 text saying what was wrong |
//! | `served/all` | controller → env worker, tools | u32 `[6, 2]`: per observation space, the sender id of its module (0: none) |
//! | `progress/all` | env worker → tools | the env worker's [`Progress`], as on `control/up` |
//! | `status/<who>` | launcher, env worker, controller, `coin plug` → `coin watch` | JSON (`crate::status`) |
//!
//! `served`, `progress` and `status` are streams of state: a subscriber that does not read
//! loses the oldest messages instead of holding up the publisher.
//!
//! Every stream has an event service of the same name beside it, notified after each send,
//! so receivers block instead of spinning.
//!
//! Request–response services (same header and payload layout; each has two event services
//! beside it, `<name>` woken by requests and `<name>/reply` by responses):
//!
//! | service | server | request → response |
//! |---|---|---|
//! | `register/controller` | controller | a [`Registration`] as JSON → a [`RegistrationReply`] as JSON (u8 data) |
//! | `grad/controller` | controller | [`Kind::GradForward`]: f32 `[L (+ S), d]` as on `emb`, + prompt tokens → f32 `[q, d]`; [`Kind::GradVjp`]: the same, with the upstream gradient `[q, d]` in aux after the slots' mask → ∂/∂obs f32 `[L (+ S), d]` |
//! | `grad/controller` | controller | [`Kind::TokenTable`]: no rows → its token embeddings, one row of f32 `[d]` per token |
//! | `grad/head/<action space>` | action head | [`Kind::GradHead`]: f32 `[q, d]`, the expert action as the one-token u32 prompt → ∂loss/∂emb f32 `[q, d]`, aux `[loss, greedy action]` |
//!
//! A refused request is answered with a [`Kind::Error`] response saying why.

use iceoryx2::prelude::ZeroCopySend;

/// Bumped whenever a message's layout changes meaning; receivers refuse other versions.
pub const SCHEMA_VERSION: u32 = 4;
/// Section alignment within a payload.
pub const ALIGN: usize = 8;
/// The most bytes a message's payload may hold (the largest the graph sends, a GPT-2 sized
/// token table, is about 150 MiB); a receiver refuses a header that asks for more.
pub const MAX_PAYLOAD: usize = 256 << 20;

/// Reads little-endian words off the front of a slice long enough for them.
struct LeReader<'a>(&'a [u8]);

impl LeReader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.0.split_at(N);
        self.0 = rest;
        head.try_into().expect("N bytes")
    }

    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }

    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
}

/// What a message is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Kind {
    Observation = 1,
    Embedding = 2,
    ActionEmbedding = 3,
    Action = 4,
    /// A process has opened its ports (control).
    Ready = 10,
    /// The launcher lets the environments go (control).
    Start = 11,
    /// Every process ends (control).
    Stop = 12,
    /// The env worker's counters (control; data: [`Progress`]).
    Progress = 13,
    /// The env worker has played every episode (control; data: per-episode results).
    Done = 14,
    /// Which module serves each observation space (served stream; see the table above).
    Served = 15,
    /// A process's message accounting and work, about once a second and when it stops
    /// (control; data: u32 × [`Stats::WIDTH`], see [`Stats`]).
    Stats = 16,
    /// The graph's nodes alive on other hosts, as the bridge of this one sees them (the
    /// `nodes/remote` stream of state; data: their ids, u8 text, one per line).
    RemoteNodes = 17,
    /// What a process tells whoever watches the graph (the `status/<who>` streams of state;
    /// data: JSON, see `crate::status`).
    Status = 18,
    /// A receiver refused a message (error streams; data: the reason).
    Error = 20,
    /// A perception module asks to be plugged in, or a tool to unplug or describe (JSON).
    Register = 30,
    RegisterReply = 31,
    /// Gradient services of the frozen modules (see the table above).
    GradForward = 40,
    GradForwardReply = 41,
    GradVjp = 42,
    GradVjpReply = 43,
    GradHead = 44,
    GradHeadReply = 45,
    /// The controller's token embedding table (a new Text or Symbol module starts from it).
    TokenTable = 46,
    TokenTableReply = 47,
}

impl Kind {
    pub fn from_u32(v: u32) -> Option<Kind> {
        Some(match v {
            1 => Kind::Observation,
            2 => Kind::Embedding,
            3 => Kind::ActionEmbedding,
            4 => Kind::Action,
            10 => Kind::Ready,
            11 => Kind::Start,
            12 => Kind::Stop,
            13 => Kind::Progress,
            14 => Kind::Done,
            15 => Kind::Served,
            16 => Kind::Stats,
            17 => Kind::RemoteNodes,
            18 => Kind::Status,
            20 => Kind::Error,
            30 => Kind::Register,
            31 => Kind::RegisterReply,
            40 => Kind::GradForward,
            41 => Kind::GradForwardReply,
            42 => Kind::GradVjp,
            43 => Kind::GradVjpReply,
            44 => Kind::GradHead,
            45 => Kind::GradHeadReply,
            46 => Kind::TokenTable,
            47 => Kind::TokenTableReply,
            _ => return None,
        })
    }
}

/// Element type of the data section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DType {
    U8 = 1,
    U32 = 2,
    F32 = 3,
}

impl DType {
    pub fn from_u32(v: u32) -> Option<DType> {
        Some(match v {
            1 => DType::U8,
            2 => DType::U32,
            3 => DType::F32,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::U32 | DType::F32 => 4,
        }
    }
}

/// The fixed header of every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct Header {
    pub kind: u32,
    pub schema_version: u32,
    /// The graph's id: two graphs on one machine never take each other's messages.
    pub graph: u64,
    /// The sending process's id (random per process).
    pub sender: u64,
    /// The sender's message counter on this stream, from 1.
    pub seq: u64,
    /// Index of the stream's space in its kind's list (observation or action spaces).
    pub space: u32,
    /// Environments (rows) in the message.
    pub rows: u32,
    /// Prompt elements per row and their type (u8 text or u32 tokens).
    pub prompt_width: u32,
    pub prompt_dtype: u32,
    /// Element type and per-row shape of the data section (`rank` of the 4 dims used).
    pub dtype: u32,
    pub rank: u32,
    pub shape: [u32; 4],
    /// f32 elements per row in the auxiliary section.
    pub aux_len: u32,
    /// For errors: the `seq` and `sender` of the refused message.
    pub about_seq: u64,
    pub about_sender: u64,
}

impl Header {
    /// Bytes of [`Header::to_wire`].
    pub const WIRE_LEN: usize = 4 * 13 + 8 * 5;

    /// The header in little-endian field order, without the padding of its `repr(C)` layout:
    /// how it crosses between hosts.
    pub fn to_wire(&self) -> [u8; Header::WIRE_LEN] {
        let mut out = [0u8; Header::WIRE_LEN];
        let mut at = 0;
        let mut put = |bytes: &[u8]| {
            out[at..at + bytes.len()].copy_from_slice(bytes);
            at += bytes.len();
        };
        for w in [self.kind, self.schema_version] {
            put(&w.to_le_bytes());
        }
        for w in [self.graph, self.sender, self.seq] {
            put(&w.to_le_bytes());
        }
        for w in [self.space, self.rows, self.prompt_width, self.prompt_dtype, self.dtype, self.rank] {
            put(&w.to_le_bytes());
        }
        for w in self.shape {
            put(&w.to_le_bytes());
        }
        put(&self.aux_len.to_le_bytes());
        for w in [self.about_seq, self.about_sender] {
            put(&w.to_le_bytes());
        }
        debug_assert_eq!(at, Header::WIRE_LEN, "every byte of the wire header is a field's");
        out
    }

    /// [`Header::to_wire`]'s inverse; `None` for fewer than [`Header::WIRE_LEN`] bytes.
    pub fn from_wire(bytes: &[u8]) -> Option<Header> {
        let mut r = LeReader(bytes.get(..Header::WIRE_LEN)?);
        Some(Header {
            kind: r.u32(),
            schema_version: r.u32(),
            graph: r.u64(),
            sender: r.u64(),
            seq: r.u64(),
            space: r.u32(),
            rows: r.u32(),
            prompt_width: r.u32(),
            prompt_dtype: r.u32(),
            dtype: r.u32(),
            rank: r.u32(),
            shape: [r.u32(), r.u32(), r.u32(), r.u32()],
            aux_len: r.u32(),
            about_seq: r.u64(),
            about_sender: r.u64(),
        })
    }

    pub fn new(kind: Kind, graph: u64, sender: u64, space: u32) -> Header {
        Header {
            kind: kind as u32,
            schema_version: SCHEMA_VERSION,
            graph,
            sender,
            seq: 0,
            space,
            rows: 0,
            prompt_width: 0,
            prompt_dtype: DType::U8 as u32,
            dtype: DType::F32 as u32,
            rank: 0,
            shape: [0; 4],
            aux_len: 0,
            about_seq: 0,
            about_sender: 0,
        }
    }

    /// A header of one row of `len` bytes of UTF-8 (names, reasons, JSON).
    pub fn text(kind: Kind, graph: u64, sender: u64, space: u32, len: usize) -> Header {
        let mut h = Header::new(kind, graph, sender, space);
        h.rows = 1;
        h.dtype = DType::U8 as u32;
        h.rank = 1;
        h.shape[0] = len as u32;
        h
    }

    /// Elements per row of the data section.
    pub fn row_elems(&self) -> usize {
        // Saturating: a shape this large never passes `Layout::of`, and asking must not panic.
        self.shape[..self.rank.min(4) as usize].iter().fold(1usize, |n, &d| n.saturating_mul(d as usize))
    }
}

/// Per-environment facts at the head of a payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Row {
    /// The environment's id, unique within the graph.
    pub env: u32,
    /// The environment's step this row is for (0 before the first action).
    pub step: u32,
    pub obs_space: u16,
    pub action_space: u16,
    /// Used prompt elements of this row.
    pub prompt_len: u16,
    /// Used data elements of this row, for variable-length data (text).
    pub data_len: u16,
}

/// The env worker's counters, in a Progress message's data section (u32 × [`Progress::WIDTH`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Progress {
    /// Environment steps taken.
    pub steps: u64,
    /// Episodes finished, of them succeeded, and in all.
    pub finished: u32,
    pub succeeded: u32,
    pub total: u32,
    /// Messages the env worker refused, or whose refusal came back to it.
    pub rejected: u32,
    /// Episodes waiting for a module of their observation space.
    pub waiting: u32,
    /// Episodes cut short because their space's module went away (they are played again).
    pub interrupted: u32,
    /// Actions that came twice for one step (after a resend or a module switch), ignored.
    pub duplicates: u32,
    /// Observations sent again because their action had not come back in time.
    pub resent: u32,
    /// Per observation space (in `ObservationSpace::ALL` order): steps taken, episodes
    /// finished (unserved ones not counted) and of them succeeded.
    pub steps_by_space: [u32; 6],
    pub finished_by_space: [u32; 6],
    pub succeeded_by_space: [u32; 6],
    /// Messages missing from the env worker's inputs (gaps in their senders' numbering).
    pub lost: u32,
    /// Step latency (an observation sent to its action back), in µs: p50, p90, p99 and the
    /// maximum over every step so far, then p50 and p99 over the steps since the last message.
    pub latency_us: [u32; 6],
}

impl Progress {
    pub const WIDTH: usize = 35;

    pub fn encode(&self) -> [u32; Progress::WIDTH] {
        let mut out = [0u32; Progress::WIDTH];
        out[..10].copy_from_slice(&[
            self.steps as u32,
            (self.steps >> 32) as u32,
            self.finished,
            self.succeeded,
            self.total,
            self.rejected,
            self.waiting,
            self.interrupted,
            self.duplicates,
            self.resent,
        ]);
        out[10..16].copy_from_slice(&self.steps_by_space);
        out[16..22].copy_from_slice(&self.finished_by_space);
        out[22..28].copy_from_slice(&self.succeeded_by_space);
        out[28] = self.lost;
        out[29..].copy_from_slice(&self.latency_us);
        out
    }

    pub fn decode(d: &[u32]) -> Option<Progress> {
        (d.len() == Progress::WIDTH).then(|| Progress {
            steps: d[0] as u64 | (d[1] as u64) << 32,
            finished: d[2],
            succeeded: d[3],
            total: d[4],
            rejected: d[5],
            waiting: d[6],
            interrupted: d[7],
            duplicates: d[8],
            resent: d[9],
            steps_by_space: std::array::from_fn(|k| d[10 + k]),
            finished_by_space: std::array::from_fn(|k| d[16 + k]),
            succeeded_by_space: std::array::from_fn(|k| d[22 + k]),
            lost: d[28],
            latency_us: std::array::from_fn(|k| d[29 + k]),
        })
    }
}

/// A process's accounting, in a Stats message's data section (u32 × [`Stats::WIDTH`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stats {
    /// Messages received and lost on its accounted streams (`transport::MessageCounts`).
    pub received: u64,
    pub lost: u64,
    /// Rows (environments) its forwards have handled so far.
    pub rows: u64,
    /// How long one forward took, receipt to send, in µs: p50 and p99 over those since the
    /// last Stats message (0 when none ran).
    pub work_p50_us: u32,
    pub work_p99_us: u32,
}

impl Stats {
    pub const WIDTH: usize = 8;

    pub fn encode(&self) -> [u32; Stats::WIDTH] {
        let split = |v: u64| [v as u32, (v >> 32) as u32];
        let [a, b] = split(self.received);
        let [c, d] = split(self.lost);
        let [e, f] = split(self.rows);
        [a, b, c, d, e, f, self.work_p50_us, self.work_p99_us]
    }

    pub fn decode(d: &[u32]) -> Option<Stats> {
        let join = |k: usize| d[k] as u64 | (d[k + 1] as u64) << 32;
        (d.len() == Stats::WIDTH).then(|| Stats { received: join(0), lost: join(2), rows: join(4), work_p50_us: d[6], work_p99_us: d[7] })
    }
}

/// What a registration request asks of the controller.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "op")]
pub enum Registration {
    /// A perception module of `space` is up and publishing on `emb/<space>`; it replaces the
    /// space's module if one is plugged.
    Plug {
        space: String,
        /// Its output, `[obs_tokens + slots, d]` per row; the controller refuses any other.
        obs_tokens: usize,
        d: usize,
        /// The pointer's slots a row, which a controller with a pointer reads (0: none sent).
        #[serde(default)]
        slots: usize,
        /// The header `sender` its embedding messages carry.
        sender: u64,
        /// Its iceoryx2 node's id (hex), watched for death.
        node: String,
        /// SHA-256 of its `model.safetensors`, for the record.
        checkpoint_sha256: String,
    },
    /// Unplug whatever module serves `space`.
    Remove { space: String },
    /// Only describe the controller.
    Describe,
}

/// The controller's answer to a [`Registration`].
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RegistrationReply {
    pub accepted: bool,
    /// Why not, or what happened.
    pub message: String,
    /// The sender id of the module this one replaced or removed.
    pub previous: Option<u64>,
    /// The controller's run folder (its config and tokenizer), `[obs_tokens, d]` it reads, and
    /// SHA-256 of its weights as they are in memory.
    pub run: String,
    pub obs_tokens: usize,
    pub d: usize,
    pub weights_sha256: String,
    /// Per observation space (in `ObservationSpace::ALL` order), the sender serving it or 0.
    pub served: Vec<u64>,
    /// The action spaces the graph has heads for (each answers on `grad/head/<space>`).
    pub action_spaces: Vec<String>,
}

/// Where each section of a payload starts, from a header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub rows: usize,
    pub prompt: usize,
    pub data: usize,
    pub aux: usize,
    pub len: usize,
}

impl Layout {
    /// The sections a header describes, or why it describes none: an unknown dtype, or sizes
    /// whose product overflows (a header off the wire may hold any value).
    pub fn of(h: &Header) -> Result<Layout, Invalid> {
        let dtype = |d: u32, what: &str| DType::from_u32(d).map(DType::size).ok_or_else(|| Invalid::Shape(format!("unknown {what} dtype {d}")));
        let (prompt_size, data_size) = (dtype(h.prompt_dtype, "prompt")?, dtype(h.dtype, "data")?);
        let rows = h.rows as usize;
        let sizes = || -> Option<Layout> {
            let elems = h.shape[..h.rank.min(4) as usize].iter().try_fold(1usize, |n, &d| n.checked_mul(d as usize))?;
            let section = |per_row: usize, size: usize| rows.checked_mul(per_row)?.checked_mul(size)?.checked_next_multiple_of(ALIGN);
            let prompt = section(std::mem::size_of::<Row>(), 1)?;
            let data = prompt.checked_add(section(h.prompt_width as usize, prompt_size)?)?;
            let aux = data.checked_add(section(elems, data_size)?)?;
            let len = aux.checked_add(rows.checked_mul(h.aux_len as usize)?.checked_mul(4)?)?;
            Some(Layout { rows, prompt, data, aux, len })
        };
        sizes().ok_or_else(|| {
            let shape = &h.shape[..h.rank.min(4) as usize];
            Invalid::Shape(format!(
                "{} rows of prompt width {}, data shape {shape:?} and aux length {} overflow a payload's size",
                h.rows, h.prompt_width, h.aux_len
            ))
        })
    }
}

/// Errors a receiver finds in a message; each says what was wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    #[error("schema version {0}, this process reads {SCHEMA_VERSION}")]
    Version(u32),
    #[error("graph {found:#x}, this is graph {expected:#x}")]
    Graph { found: u64, expected: u64 },
    #[error("message kind {found}, this stream carries {expected:?}")]
    Kind { found: u32, expected: Kind },
    #[error("space {found} on the stream of space {expected}")]
    Space { found: u32, expected: u32 },
    #[error("{0}")]
    Shape(String),
    #[error("the payload has {found} bytes, its header says {expected}")]
    Length { found: usize, expected: usize },
    #[error("row {row}: {what}")]
    Row { row: usize, what: String },
    #[error("row {row} holds a value that is not finite ({value})")]
    NotFinite { row: usize, value: f32 },
    #[error("environment {0} is not one of this graph's")]
    UnknownEnv(u32),
    #[error("environment {env} at step {found}, expected step {expected}")]
    StepOrder { env: u32, found: u32, expected: u32 },
}

/// A received message, read in place.
pub struct View<'a> {
    pub header: &'a Header,
    pub payload: &'a [u8],
    pub layout: Layout,
}

impl<'a> View<'a> {
    /// Checks the header against what the stream carries and the payload against the header.
    pub fn new(header: &'a Header, payload: &'a [u8], graph: u64, kind: Kind, space: Option<u32>) -> Result<View<'a>, Invalid> {
        if header.schema_version != SCHEMA_VERSION {
            return Err(Invalid::Version(header.schema_version));
        }
        if header.graph != graph {
            return Err(Invalid::Graph { found: header.graph, expected: graph });
        }
        if header.kind != kind as u32 {
            return Err(Invalid::Kind { found: header.kind, expected: kind });
        }
        if let Some(s) = space
            && header.space != s
        {
            return Err(Invalid::Space { found: header.space, expected: s });
        }
        if header.rank > 4 {
            return Err(Invalid::Shape(format!("rank {} is more than 4", header.rank)));
        }
        let layout = Layout::of(header)?;
        if layout.len > MAX_PAYLOAD {
            return Err(Invalid::Shape(format!("{} rows asking for a payload of {} bytes; a message holds at most {MAX_PAYLOAD}", header.rows, layout.len)));
        }
        if payload.len() < layout.len {
            return Err(Invalid::Length { found: payload.len(), expected: layout.len });
        }
        // iceoryx2 hands out payloads aligned to ALIGN; the sections are cast to u32 and f32 in place.
        if layout.len > 0 && !(payload.as_ptr() as usize).is_multiple_of(ALIGN) {
            return Err(Invalid::Shape(format!("the payload at {:p} is not {ALIGN}-byte aligned", payload.as_ptr())));
        }
        let view = View { header, payload, layout };
        // A prompt past its row's slot would be read out of the next row, or out of the payload.
        if let Some((r, row)) = view.rows().iter().enumerate().find(|(_, row)| row.prompt_len as u32 > header.prompt_width) {
            return Err(Invalid::Row { row: r, what: format!("a prompt of {} elements in a prompt width of {}", row.prompt_len, header.prompt_width) });
        }
        Ok(view)
    }

    pub fn rows(&self) -> &'a [Row] {
        let n = self.layout.rows;
        cast(&self.payload[..n * std::mem::size_of::<Row>()])
    }

    fn section(&self, start: usize, bytes: usize) -> &'a [u8] {
        &self.payload[start..start + bytes]
    }

    /// Row `r`'s prompt as bytes (UTF-8 text).
    pub fn prompt_bytes(&self, r: usize) -> &'a [u8] {
        let w = self.header.prompt_width as usize;
        let all = self.section(self.layout.prompt, self.layout.rows * w);
        &all[r * w..r * w + self.rows()[r].prompt_len as usize]
    }

    /// Row `r`'s prompt as token ids (none if the prompt's elements are not 4 bytes wide).
    pub fn prompt_tokens(&self, r: usize) -> &'a [u32] {
        if !wide(self.header.prompt_dtype) {
            return &[];
        }
        let w = self.header.prompt_width as usize;
        let all: &[u32] = cast(self.section(self.layout.prompt, self.layout.rows * w * 4));
        &all[r * w..r * w + self.rows()[r].prompt_len as usize]
    }

    pub fn data_u8(&self) -> &'a [u8] {
        self.section(self.layout.data, self.layout.rows * self.header.row_elems())
    }

    /// The data as u32 (none if its elements are not 4 bytes wide: check with `expect_data`).
    pub fn data_u32(&self) -> &'a [u32] {
        self.data_wide()
    }

    /// The data as f32 (none if its elements are not 4 bytes wide: check with `expect_data`).
    pub fn data_f32(&self) -> &'a [f32] {
        self.data_wide()
    }

    fn data_wide<T: bytemuck::Pod>(&self) -> &'a [T] {
        if !wide(self.header.dtype) {
            return &[];
        }
        cast(self.section(self.layout.data, self.layout.rows * self.header.row_elems() * 4))
    }

    pub fn aux_f32(&self) -> &'a [f32] {
        cast(self.section(self.layout.aux, self.layout.rows * self.header.aux_len as usize * 4))
    }

    /// Checks that the data has the per-row shape `shape` and dtype `dtype`.
    pub fn expect_data(&self, dtype: DType, shape: &[u32]) -> Result<(), Invalid> {
        let h = self.header;
        let got = &h.shape[..h.rank as usize];
        if h.dtype != dtype as u32 || got != shape {
            return Err(Invalid::Shape(format!("data {:?} of dtype {}, expected {shape:?} of {dtype:?}", got, h.dtype)));
        }
        Ok(())
    }

    /// Checks every f32 of the data and aux sections is finite.
    pub fn expect_finite(&self) -> Result<(), Invalid> {
        let per = self.header.row_elems().max(1);
        if self.header.dtype == DType::F32 as u32
            && let Some(i) = self.data_f32().iter().position(|v| !v.is_finite())
        {
            return Err(Invalid::NotFinite { row: i / per, value: self.data_f32()[i] });
        }
        let aux = (self.header.aux_len as usize).max(1);
        if let Some(i) = self.aux_f32().iter().position(|v| !v.is_finite()) {
            return Err(Invalid::NotFinite { row: i / aux, value: self.aux_f32()[i] });
        }
        Ok(())
    }
}

/// Whether elements of this dtype are 4 bytes: a u8 section read as u32 would run past its end.
fn wide(dtype: u32) -> bool {
    DType::from_u32(dtype).is_some_and(|d| d.size() == 4)
}

/// `bytes` as `T`s; an empty section is never cast, since its pointer need not be aligned.
fn cast<T: bytemuck::Pod>(bytes: &[u8]) -> &[T] {
    if bytes.is_empty() { &[] } else { bytemuck::cast_slice(bytes) }
}

/// Builds a payload in a buffer (the loaned sample's memory).
pub struct Writer<'a> {
    pub buf: &'a mut [u8],
    pub layout: Layout,
    pub header: Header,
}

impl<'a> Writer<'a> {
    /// Bytes a message with this header needs.
    pub fn len(h: &Header) -> usize {
        Layout::of(h).expect("our own dtypes and sizes").len
    }

    /// `buf` must be zeroed, so the padding between sections carries no old bytes.
    pub fn new(buf: &'a mut [u8], header: Header) -> Writer<'a> {
        let layout = Layout::of(&header).expect("our own dtypes and sizes");
        assert!(buf.len() >= layout.len, "the loan holds the message");
        Writer { buf, layout, header }
    }

    pub fn rows_mut(&mut self) -> &mut [Row] {
        let n = self.header.rows as usize;
        bytemuck::cast_slice_mut(&mut self.buf[..n * std::mem::size_of::<Row>()])
    }

    pub fn prompt_u8_mut(&mut self) -> &mut [u8] {
        let n = self.header.rows as usize * self.header.prompt_width as usize;
        &mut self.buf[self.layout.prompt..self.layout.prompt + n]
    }

    pub fn prompt_u32_mut(&mut self) -> &mut [u32] {
        let n = self.header.rows as usize * self.header.prompt_width as usize;
        bytemuck::cast_slice_mut(&mut self.buf[self.layout.prompt..self.layout.prompt + 4 * n])
    }

    pub fn data_u8_mut(&mut self) -> &mut [u8] {
        let n = self.header.rows as usize * self.header.row_elems();
        &mut self.buf[self.layout.data..self.layout.data + n]
    }

    pub fn data_u32_mut(&mut self) -> &mut [u32] {
        let n = self.header.rows as usize * self.header.row_elems();
        bytemuck::cast_slice_mut(&mut self.buf[self.layout.data..self.layout.data + 4 * n])
    }

    pub fn data_f32_mut(&mut self) -> &mut [f32] {
        let n = self.header.rows as usize * self.header.row_elems();
        bytemuck::cast_slice_mut(&mut self.buf[self.layout.data..self.layout.data + 4 * n])
    }

    pub fn aux_f32_mut(&mut self) -> &mut [f32] {
        let n = self.header.rows as usize * self.header.aux_len as usize;
        bytemuck::cast_slice_mut(&mut self.buf[self.layout.aux..self.layout.aux + 4 * n])
    }
}

/// `coin/<graph>/<stream>/<space>`.
pub fn service_name(graph: &str, stream: &str, space: &str) -> String {
    format!("coin/{graph}/{stream}/{space}")
}

/// The numeric id of a graph name, carried in every header: stable across processes and builds.
pub fn graph_id(name: &str) -> u64 {
    coin_modules::eval::digest(name.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_crosses_the_wire_unchanged_and_a_short_one_is_refused() {
        // Every field a different value, so a swapped or skipped field shows.
        let h = Header {
            kind: 1,
            schema_version: 2,
            graph: 3 << 40,
            sender: 4 << 41,
            seq: 5 << 42,
            space: 6,
            rows: 7,
            prompt_width: 8,
            prompt_dtype: 9,
            dtype: 10,
            rank: 11,
            shape: [12, 13, 14, 15],
            aux_len: 16,
            about_seq: 17 << 43,
            about_sender: 18 << 44,
        };
        let wire = h.to_wire();
        assert_eq!(Header::from_wire(&wire), Some(h));
        assert_eq!(Header::from_wire(&wire[..Header::WIRE_LEN - 1]), None);
    }
}
