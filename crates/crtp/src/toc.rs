//! Table-of-contents (TOC) machinery shared by the parameter (port 2) and log (port 5)
//! subsystems: the channel-0 messages, the [`Toc`] lookup table, a [`TocCache`] and the
//! [`TocFetcher`] download state machine.
//!
//! Only TOC v2 (16-bit ids, CRTP protocol 4 and later) is spoken. Both subsystems use the same
//! layouts on channel 0 (crazyflie-firmware: src/modules/src/param_logic.c `paramTOCProcess`,
//! src/modules/src/log.c `logTOCProcess`):
//!
//! | request | reply |
//! |---|---|
//! | `03` GET_INFO_V2 | `03, count u16, crc32 u32` (+ `max_blocks u8, max_ops u8` on port 5) |
//! | `02, id u16` GET_ITEM_V2 | `02, id u16, type u8, group\0, name\0`; id out of range: `02` alone |
//!
//! A client drives the download like cflib does (crazyflie-lib-python: cflib/crazyflie/toc.py,
//! cflib/crazyflie/toccache.py): ask for the info, look the CRC up in a cache, and only on a
//! miss fetch every item by id. Unlike cflib this machine keeps a bounded window of item
//! requests in flight and retries requests that got no reply.

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use streamline_core::Timestamp;
use thiserror::Error;

use crate::command::{Field, Value};
use crate::error::DecodeError;
use crate::packet::{MAX_DATA, Packet};
use crate::wire::{Reader, Writer};

/// Defines the channel-0 TOC request and reply wrappers of one port (param or log): the
/// layouts are shared, only the port, the info reply's log limits and the names differ.
macro_rules! toc_port_messages {
    ($req:ident, $reply:ident, $port:expr, $with_limits:expr, $name:literal) => {
        #[doc = concat!("Port ", stringify!($port), " channel 0 request: a ", $name, " TOC request.")]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub struct $req(pub $crate::toc::TocRequest);

        impl $crate::command::Command for $req {
            const PORT: u8 = $port;
            const CHANNEL: u8 = 0;
            fn encode(&self) -> $crate::packet::Packet {
                self.0.encode_on(Self::PORT)
            }
            fn decode(packet: &$crate::packet::Packet) -> Result<Self, $crate::error::DecodeError> {
                Self::check_port(packet, concat!($name, " TOC request"))?;
                $crate::toc::TocRequest::decode_data(
                    packet.data(),
                    Self::PORT,
                    concat!($name, " TOC request"),
                )
                .map(Self)
            }
        }

        impl $crate::command::Describe for $req {
            fn kind(&self) -> &'static str {
                match self.0 {
                    $crate::toc::TocRequest::GetInfo => concat!($name, "_toc_get_info"),
                    $crate::toc::TocRequest::GetItem { .. } => concat!($name, "_toc_get_item"),
                }
            }
            fn fields(&self) -> Vec<$crate::command::Field> {
                self.0.describe_fields()
            }
        }

        #[doc = concat!("Port ", stringify!($port), " channel 0 reply: a ", $name, " TOC reply.")]
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        pub struct $reply(pub $crate::toc::TocReply);

        impl $crate::command::Command for $reply {
            const PORT: u8 = $port;
            const CHANNEL: u8 = 0;
            fn encode(&self) -> $crate::packet::Packet {
                self.0.encode_on(Self::PORT)
            }
            fn decode(packet: &$crate::packet::Packet) -> Result<Self, $crate::error::DecodeError> {
                Self::check_port(packet, concat!($name, " TOC reply"))?;
                $crate::toc::TocReply::decode_data(
                    packet.data(),
                    Self::PORT,
                    $with_limits,
                    concat!($name, " TOC reply"),
                )
                .map(Self)
            }
        }

        impl $crate::command::Describe for $reply {
            fn kind(&self) -> &'static str {
                match self.0 {
                    $crate::toc::TocReply::Info { .. } => concat!($name, "_toc_info"),
                    $crate::toc::TocReply::Item(_) => concat!($name, "_toc_item"),
                    $crate::toc::TocReply::NoSuchItem => concat!($name, "_toc_no_item"),
                }
            }
            fn fields(&self) -> Vec<$crate::command::Field> {
                self.0.describe_fields()
            }
        }
    };
}
pub(crate) use toc_port_messages;

/// Channel of the TOC on both the param and the log port.
pub const TOC_CHANNEL: u8 = 0;
/// Command byte of GET_ITEM_V2.
pub const CMD_GET_ITEM_V2: u8 = 2;
/// Command byte of GET_INFO_V2.
pub const CMD_GET_INFO_V2: u8 = 3;

/// Most bytes of `group` plus `name` in an item reply: 30 data bytes minus the command, the
/// id, the type and two NULs (the firmware asserts on longer names at boot).
pub const MAX_NAME_BYTES: usize = MAX_DATA - 6;

/// Build a packet from a writer whose contents the caller has already bounded.
///
/// Every message type in this crate's subsystem modules checks its sizes when it is
/// constructed, so the writer never overflows and the port/channel are constants; the
/// fallback to a null packet (which the firmware ignores) only exists so that `encode` stays
/// infallible as the [`crate::Command`] trait demands.
pub(crate) fn finish(w: &Writer, port: u8, channel: u8) -> Packet {
    match w.packet(port, channel) {
        Ok(p) => p,
        Err(_) => {
            debug_assert!(false, "bounded message overflowed a packet");
            Packet::NULL
        }
    }
}

/// Reply to GET_INFO_V2: how many items the TOC has and its CRC32 (the cache key).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TocInfo {
    /// number of items (ids run 0..count)
    pub count: u16,
    /// CRC32 the firmware computes over its TOC description; equal CRCs mean equal TOCs
    pub crc32: u32,
}

/// Extra limits the log subsystem appends to its info reply (crazyflie-firmware:
/// src/modules/src/log.c `LOG_MAX_BLOCKS`, `LOG_MAX_OPS`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LogLimits {
    /// most log blocks that can exist at once (16 in the firmware)
    pub max_blocks: u8,
    /// most variables over all blocks (128 in the firmware)
    pub max_ops: u8,
}

/// One TOC entry: id, type byte and its `group.name`.
///
/// Fields are private so that every value fits an item reply (group + name at most
/// [`MAX_NAME_BYTES`] bytes, no NUL inside).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct TocItem {
    id: u16,
    type_byte: u8,
    group: String,
    name: String,
}

/// Why a [`TocItem`] cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TocItemError {
    /// group and name together are too long for an item reply
    #[error("TOC name {group}.{name} is {len} bytes; at most 24 fit an item reply")]
    TooLong {
        /// group name
        group: String,
        /// variable name
        name: String,
        /// bytes of group plus name
        len: usize,
    },
    /// a NUL byte inside a name would end it early on the wire
    #[error("TOC name contains a NUL byte")]
    Nul,
}

impl TocItem {
    /// A TOC entry; fails if `group` and `name` do not fit one item reply.
    pub fn new(id: u16, type_byte: u8, group: &str, name: &str) -> Result<TocItem, TocItemError> {
        if group.contains('\0') || name.contains('\0') {
            return Err(TocItemError::Nul);
        }
        let len = group.len() + name.len();
        if len > MAX_NAME_BYTES {
            return Err(TocItemError::TooLong {
                group: group.to_owned(),
                name: name.to_owned(),
                len,
            });
        }
        Ok(TocItem {
            id,
            type_byte,
            group: group.to_owned(),
            name: name.to_owned(),
        })
    }

    /// The id used on the wire by read, write and log-block commands.
    pub fn id(&self) -> u16 {
        self.id
    }

    /// The raw type byte (meaning differs between param and log; see those modules).
    pub fn type_byte(&self) -> u8 {
        self.type_byte
    }

    /// Group, e.g. `stabilizer`.
    pub fn group(&self) -> &str {
        &self.group
    }

    /// Name within the group, e.g. `estimator`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// `group.name`, the form every lookup uses.
    pub fn full_name(&self) -> String {
        format!("{}.{}", self.group, self.name)
    }
}

/// A downloaded TOC: items by id and by `group.name`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Toc {
    items: BTreeMap<u16, TocItem>,
    by_name: HashMap<String, u16>,
}

impl Toc {
    /// A TOC from its items; a later item with an id or a name already present replaces the
    /// earlier one (a firmware TOC never has duplicates).
    pub fn new(items: impl IntoIterator<Item = TocItem>) -> Toc {
        let mut toc = Toc::default();
        for item in items {
            toc.insert(item);
        }
        toc
    }

    fn insert(&mut self, item: TocItem) {
        if let Some(old) = self.items.get(&item.id) {
            self.by_name.remove(&old.full_name());
        }
        if let Some(old_id) = self.by_name.insert(item.full_name(), item.id) {
            if old_id != item.id {
                self.items.remove(&old_id);
            }
        }
        self.items.insert(item.id, item);
    }

    /// Number of items.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// True if the TOC has no items.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The item with this id.
    pub fn get(&self, id: u16) -> Option<&TocItem> {
        self.items.get(&id)
    }

    /// The item called `full_name` (`group.name`).
    pub fn find(&self, full_name: &str) -> Option<&TocItem> {
        self.by_name
            .get(full_name)
            .and_then(|id| self.items.get(id))
    }

    /// The id of `full_name`.
    pub fn id_of(&self, full_name: &str) -> Option<u16> {
        self.by_name.get(full_name).copied()
    }

    /// Items in id order.
    pub fn iter(&self) -> impl Iterator<Item = &TocItem> {
        self.items.values()
    }
}

/// A store of downloaded TOCs keyed by their CRC32 (cflib keeps one per CRC on disk; the
/// station may share one cache between all Crazyflies running the same firmware).
pub trait TocCache {
    /// The TOC stored under `crc`, if any.
    fn get(&self, crc: u32) -> Option<Toc>;
    /// Store `toc` under `crc`.
    fn put(&mut self, crc: u32, toc: &Toc);
}

/// A [`TocCache`] in memory.
#[derive(Debug, Clone, Default)]
pub struct MemoryTocCache {
    tocs: HashMap<u32, Toc>,
}

impl MemoryTocCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of TOCs stored.
    pub fn len(&self) -> usize {
        self.tocs.len()
    }

    /// True if nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.tocs.is_empty()
    }
}

impl TocCache for MemoryTocCache {
    fn get(&self, crc: u32) -> Option<Toc> {
        self.tocs.get(&crc).cloned()
    }

    fn put(&mut self, crc: u32, toc: &Toc) {
        self.tocs.insert(crc, toc.clone());
    }
}

/// A cache that never stores anything, for callers that always download.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoTocCache;

impl TocCache for NoTocCache {
    fn get(&self, _crc: u32) -> Option<Toc> {
        None
    }

    fn put(&mut self, _crc: u32, _toc: &Toc) {}
}

/// A TOC request (host to Crazyflie, channel 0), port-independent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TocRequest {
    /// `03`: GET_INFO_V2
    GetInfo,
    /// `02, id u16`: GET_ITEM_V2
    GetItem {
        /// item id
        id: u16,
    },
}

impl TocRequest {
    /// The request as a packet on `port`, channel 0.
    pub fn encode_on(&self, port: u8) -> Packet {
        let mut w = Writer::new();
        match *self {
            TocRequest::GetInfo => w.u8(CMD_GET_INFO_V2),
            TocRequest::GetItem { id } => w.u8(CMD_GET_ITEM_V2).u16(id),
        };
        finish(&w, port, TOC_CHANNEL)
    }

    /// Decode the data bytes of a TOC request (port and channel already checked).
    pub fn decode_data(data: &[u8], port: u8, what: &'static str) -> Result<Self, DecodeError> {
        let mut r = Reader::new(data, what);
        let req = match r.u8()? {
            CMD_GET_INFO_V2 => TocRequest::GetInfo,
            CMD_GET_ITEM_V2 => TocRequest::GetItem { id: r.u16()? },
            byte => {
                return Err(DecodeError::UnknownType {
                    port,
                    channel: TOC_CHANNEL,
                    byte,
                });
            }
        };
        r.finish()?;
        Ok(req)
    }

    /// Fields for [`Describe`](crate::Describe).
    pub fn describe_fields(&self) -> Vec<Field> {
        match *self {
            TocRequest::GetInfo => vec![Field::new("command", Value::Int(CMD_GET_INFO_V2 as i64))],
            TocRequest::GetItem { id } => vec![
                Field::new("command", Value::Int(CMD_GET_ITEM_V2 as i64)),
                Field::new("id", Value::Int(id as i64)),
            ],
        }
    }
}

/// A TOC reply (Crazyflie to host, channel 0), port-independent.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum TocReply {
    /// reply to GET_INFO_V2; `limits` is present on the log port only
    Info {
        /// count and CRC
        info: TocInfo,
        /// log block limits (port 5 only)
        limits: Option<LogLimits>,
    },
    /// reply to GET_ITEM_V2 for an existing id
    Item(TocItem),
    /// reply to GET_ITEM_V2 for an id past the end: the firmware sends `02` alone, without
    /// the id
    NoSuchItem,
}

impl TocReply {
    /// The reply as a packet on `port`, channel 0.
    pub fn encode_on(&self, port: u8) -> Packet {
        let mut w = Writer::new();
        match self {
            TocReply::Info { info, limits } => {
                w.u8(CMD_GET_INFO_V2).u16(info.count).u32(info.crc32);
                if let Some(l) = limits {
                    w.u8(l.max_blocks).u8(l.max_ops);
                }
            }
            TocReply::Item(item) => {
                w.u8(CMD_GET_ITEM_V2)
                    .u16(item.id)
                    .u8(item.type_byte)
                    .cstr(&item.group)
                    .cstr(&item.name);
            }
            TocReply::NoSuchItem => {
                w.u8(CMD_GET_ITEM_V2);
            }
        }
        finish(&w, port, TOC_CHANNEL)
    }

    /// Decode the data bytes of a TOC reply. `with_limits` selects the log layout of the info
    /// reply (9 bytes) over the param one (7 bytes).
    pub fn decode_data(
        data: &[u8],
        port: u8,
        with_limits: bool,
        what: &'static str,
    ) -> Result<Self, DecodeError> {
        let mut r = Reader::new(data, what);
        let reply = match r.u8()? {
            CMD_GET_INFO_V2 => {
                let info = TocInfo {
                    count: r.u16()?,
                    crc32: r.u32()?,
                };
                let limits = if with_limits {
                    Some(LogLimits {
                        max_blocks: r.u8()?,
                        max_ops: r.u8()?,
                    })
                } else {
                    None
                };
                TocReply::Info { info, limits }
            }
            CMD_GET_ITEM_V2 if data.len() == 1 => TocReply::NoSuchItem,
            CMD_GET_ITEM_V2 => {
                let id = r.u16()?;
                let type_byte = r.u8()?;
                let offset = r.offset();
                let group = r.cstr()?;
                let name = r.cstr()?;
                let item = TocItem::new(id, type_byte, &group, &name).map_err(|_| {
                    DecodeError::Invalid {
                        what,
                        offset,
                        reason: "TOC name too long or contains NUL",
                    }
                })?;
                TocReply::Item(item)
            }
            byte => {
                return Err(DecodeError::UnknownType {
                    port,
                    channel: TOC_CHANNEL,
                    byte,
                });
            }
        };
        r.finish()?;
        Ok(reply)
    }

    /// Fields for [`Describe`](crate::Describe).
    pub fn describe_fields(&self) -> Vec<Field> {
        match self {
            TocReply::Info { info, limits } => {
                let mut f = vec![
                    Field::new("command", Value::Int(CMD_GET_INFO_V2 as i64)),
                    Field::new("count", Value::Int(info.count as i64)),
                    Field::new("crc32", Value::Int(info.crc32 as i64)),
                ];
                if let Some(l) = limits {
                    f.push(Field::new("max_blocks", Value::Int(l.max_blocks as i64)));
                    f.push(Field::new("max_ops", Value::Int(l.max_ops as i64)));
                }
                f
            }
            TocReply::Item(item) => vec![
                Field::new("command", Value::Int(CMD_GET_ITEM_V2 as i64)),
                Field::new("id", Value::Int(item.id as i64)),
                Field::new("type", Value::Int(item.type_byte as i64)),
                Field::new("group", Value::Text(item.group.clone())),
                Field::new("name", Value::Text(item.name.clone())),
            ],
            TocReply::NoSuchItem => {
                vec![Field::new("command", Value::Int(CMD_GET_ITEM_V2 as i64))]
            }
        }
    }
}

/// How long to wait for a reply and how often to ask again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// time without a reply after which a request is sent again
    pub timeout: Duration,
    /// resends allowed per request before it fails (0 = send once)
    pub max_retries: u32,
}

impl Default for RetryPolicy {
    /// 250 ms and 5 retries: a TOC item round trip over the radio takes a few milliseconds,
    /// and cflib's link gives up after about a second of silence, so six tries at 250 ms
    /// outlast any transient loss the link itself survives.
    fn default() -> Self {
        RetryPolicy {
            timeout: Duration::from_millis(250),
            max_retries: 5,
        }
    }
}

/// What a state machine wants done after an input: packets to send now, and when to call its
/// `poll` next (`None`: nothing is pending).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Step {
    /// packets to send, in order
    pub send: Vec<Packet>,
    /// next time-out deadline
    pub deadline: Option<Timestamp>,
}

/// Settings of a [`TocFetcher`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TocFetcherConfig {
    /// timeouts and retries per request
    pub retry: RetryPolicy,
    /// most item requests in flight at once (at least 1; cflib uses 1). The firmware answers
    /// TOC requests in order from one task, so a small window only removes idle round trips.
    pub window: u16,
}

impl Default for TocFetcherConfig {
    fn default() -> Self {
        TocFetcherConfig {
            retry: RetryPolicy::default(),
            window: 4,
        }
    }
}

/// Why a TOC download failed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TocError {
    /// GET_INFO_V2 got no reply
    #[error("TOC info request on port {port} got no reply after {retries} retries")]
    InfoTimeout {
        /// CRTP port
        port: u8,
        /// resends made
        retries: u32,
    },
    /// GET_ITEM_V2 for `id` got no reply
    #[error("TOC item {id} on port {port} got no reply after {retries} retries")]
    ItemTimeout {
        /// CRTP port
        port: u8,
        /// the item that never arrived
        id: u16,
        /// resends made
        retries: u32,
    },
    /// the Crazyflie said an id below the advertised count does not exist
    #[error("Crazyflie has no TOC item {id} on port {port} although it announced {count} items")]
    NoSuchItem {
        /// CRTP port
        port: u8,
        /// the lowest id in flight when the answer came
        id: u16,
        /// announced item count
        count: u16,
    },
}

/// Result of a finished TOC download.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TocOutcome {
    /// the TOC
    pub toc: Toc,
    /// the info reply it belongs to
    pub info: TocInfo,
    /// log limits (port 5 only)
    pub limits: Option<LogLimits>,
    /// true if the TOC came from the cache and no item was downloaded
    pub from_cache: bool,
}

#[derive(Debug, Clone, Copy)]
struct Attempt {
    deadline: Timestamp,
    retries: u32,
}

#[derive(Debug, Clone)]
enum Phase {
    Idle,
    Info(Attempt),
    Items {
        info: TocInfo,
        limits: Option<LogLimits>,
        items: BTreeMap<u16, TocItem>,
        next: u32,
        in_flight: BTreeMap<u16, Attempt>,
    },
    Finished,
}

/// The TOC download client for one port (2 or 5).
///
/// Drive it with [`start`](Self::start), feed it every channel-0 packet from that port with
/// [`handle`](Self::handle), and call [`poll`](Self::poll) when the returned deadline passes.
/// When it finishes, [`take_outcome`](Self::take_outcome) yields the TOC or the error.
#[derive(Debug, Clone)]
pub struct TocFetcher {
    port: u8,
    with_limits: bool,
    config: TocFetcherConfig,
    phase: Phase,
    outcome: Option<Result<TocOutcome, TocError>>,
}

impl TocFetcher {
    /// A fetcher for `port`; `with_limits` selects the log info layout (port 5).
    pub fn new(port: u8, with_limits: bool, config: TocFetcherConfig) -> TocFetcher {
        TocFetcher {
            port,
            with_limits,
            config,
            phase: Phase::Idle,
            outcome: None,
        }
    }

    /// The port this fetcher talks on.
    pub fn port(&self) -> u8 {
        self.port
    }

    /// True between `start` and the end of the download.
    pub fn is_running(&self) -> bool {
        matches!(self.phase, Phase::Info(_) | Phase::Items { .. })
    }

    /// (Re)start the download: sends GET_INFO_V2. Any previous outcome is dropped.
    pub fn start(&mut self, now: Timestamp) -> Step {
        self.outcome = None;
        let attempt = Attempt {
            deadline: now + self.config.retry.timeout,
            retries: 0,
        };
        self.phase = Phase::Info(attempt);
        Step {
            send: vec![TocRequest::GetInfo.encode_on(self.port)],
            deadline: Some(attempt.deadline),
        }
    }

    /// The earliest time-out deadline, if a request is in flight.
    pub fn deadline(&self) -> Option<Timestamp> {
        match &self.phase {
            Phase::Info(a) => Some(a.deadline),
            Phase::Items { in_flight, .. } => in_flight.values().map(|a| a.deadline).min(),
            Phase::Idle | Phase::Finished => None,
        }
    }

    /// The finished download's result, once; `None` while running or idle.
    pub fn take_outcome(&mut self) -> Option<Result<TocOutcome, TocError>> {
        self.outcome.take()
    }

    /// Feed a packet received on this fetcher's port. Packets on other ports or channels,
    /// undecodable ones and unsolicited replies are ignored (a malformed item reply simply
    /// leaves its request to time out and be retried).
    pub fn handle(&mut self, packet: &Packet, now: Timestamp, cache: &mut dyn TocCache) -> Step {
        if packet.port() != self.port || packet.channel() != TOC_CHANNEL {
            return self.idle_step();
        }
        let Ok(reply) =
            TocReply::decode_data(packet.data(), self.port, self.with_limits, "TOC reply")
        else {
            return self.idle_step();
        };
        match (&mut self.phase, reply) {
            (Phase::Info(_), TocReply::Info { info, limits }) => {
                if let Some(toc) = cache.get(info.crc32) {
                    // A cached TOC of another size under the same CRC is a collision or a
                    // corrupt cache: download instead of trusting it.
                    if toc.len() == info.count as usize {
                        self.finish(Ok(TocOutcome {
                            toc,
                            info,
                            limits,
                            from_cache: true,
                        }));
                        return self.idle_step();
                    }
                }
                self.phase = Phase::Items {
                    info,
                    limits,
                    items: BTreeMap::new(),
                    next: 0,
                    in_flight: BTreeMap::new(),
                };
                self.fill_window(now, cache)
            }
            (
                Phase::Items {
                    in_flight, items, ..
                },
                TocReply::Item(item),
            ) => {
                if in_flight.remove(&item.id).is_some() {
                    items.insert(item.id, item);
                }
                self.fill_window(now, cache)
            }
            (
                Phase::Items {
                    in_flight, info, ..
                },
                TocReply::NoSuchItem,
            ) => {
                if let Some(&id) = in_flight.keys().next() {
                    let err = TocError::NoSuchItem {
                        port: self.port,
                        id,
                        count: info.count,
                    };
                    self.finish(Err(err));
                }
                self.idle_step()
            }
            _ => self.idle_step(),
        }
    }

    /// Resend requests whose deadline has passed; fails the download when one has used up
    /// its retries.
    pub fn poll(&mut self, now: Timestamp) -> Step {
        let timeout = self.config.retry.timeout;
        let max = self.config.retry.max_retries;
        let port = self.port;
        let mut send = Vec::new();
        let mut failure = None;
        match &mut self.phase {
            Phase::Info(a) if a.deadline <= now => {
                if a.retries >= max {
                    failure = Some(TocError::InfoTimeout {
                        port,
                        retries: a.retries,
                    });
                } else {
                    a.retries += 1;
                    a.deadline = now + timeout;
                    send.push(TocRequest::GetInfo.encode_on(port));
                }
            }
            Phase::Items { in_flight, .. } => {
                for (&id, a) in in_flight.iter_mut() {
                    if a.deadline > now {
                        continue;
                    }
                    if a.retries >= max {
                        failure = Some(TocError::ItemTimeout {
                            port,
                            id,
                            retries: a.retries,
                        });
                        break;
                    }
                    a.retries += 1;
                    a.deadline = now + timeout;
                    send.push(TocRequest::GetItem { id }.encode_on(port));
                }
            }
            _ => {}
        }
        if let Some(err) = failure {
            self.finish(Err(err));
            return self.idle_step();
        }
        Step {
            send,
            deadline: self.deadline(),
        }
    }

    fn fill_window(&mut self, now: Timestamp, cache: &mut dyn TocCache) -> Step {
        let port = self.port;
        let window = self.config.window.max(1) as usize;
        let deadline = now + self.config.retry.timeout;
        let mut send = Vec::new();
        let Phase::Items {
            info,
            limits,
            items,
            next,
            in_flight,
        } = &mut self.phase
        else {
            return self.idle_step();
        };
        while in_flight.len() < window && *next < info.count as u32 {
            // `next < count <= u16::MAX` so the conversion cannot fail.
            let id = u16::try_from(*next).unwrap_or(u16::MAX);
            *next += 1;
            in_flight.insert(
                id,
                Attempt {
                    deadline,
                    retries: 0,
                },
            );
            send.push(TocRequest::GetItem { id }.encode_on(port));
        }
        if in_flight.is_empty() && *next >= info.count as u32 {
            let toc = Toc::new(std::mem::take(items).into_values());
            let info = *info;
            let limits = *limits;
            cache.put(info.crc32, &toc);
            self.finish(Ok(TocOutcome {
                toc,
                info,
                limits,
                from_cache: false,
            }));
        }
        Step {
            send,
            deadline: self.deadline(),
        }
    }

    fn finish(&mut self, outcome: Result<TocOutcome, TocError>) {
        self.phase = Phase::Finished;
        self.outcome = Some(outcome);
    }

    fn idle_step(&self) -> Step {
        Step {
            send: Vec::new(),
            deadline: self.deadline(),
        }
    }
}

/// Description of an errno value the param and log subsystems reply with.
pub fn errno_meaning(errno: u8) -> &'static str {
    match errno {
        0 => "ok",
        2 => "ENOENT: no such item or block",
        7 => "E2BIG: block too large",
        8 => "ENOEXEC: unknown command",
        12 => "ENOMEM: out of blocks or variables",
        13 => "EACCES: read-only",
        17 => "EEXIST: block already exists",
        22 => "EINVAL: type mismatch",
        _ => "unknown error",
    }
}

/// Test fixtures shared by the param and log tests: a TOC server that answers channel 0 the
/// way the firmware does.
#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// Serves a TOC on one port per the firmware rules.
    pub(crate) struct FakeTocServer {
        pub port: u8,
        pub items: Vec<TocItem>,
        pub crc32: u32,
        pub limits: Option<LogLimits>,
        /// item requests seen (to prove a cache hit downloads nothing)
        pub item_requests: usize,
        /// drop the first reply to each of these ids (to force retries)
        pub drop_once: Vec<u16>,
        /// never answer these ids
        pub never: Vec<u16>,
    }

    impl FakeTocServer {
        pub(crate) fn new(port: u8, items: Vec<TocItem>, crc32: u32) -> Self {
            FakeTocServer {
                port,
                items,
                crc32,
                limits: None,
                item_requests: 0,
                drop_once: Vec::new(),
                never: Vec::new(),
            }
        }

        /// Answer a channel-0 request; `None` for no reply.
        pub(crate) fn answer(&mut self, req: &Packet) -> Option<Packet> {
            let r = TocRequest::decode_data(req.data(), self.port, "fake").ok()?;
            let reply = match r {
                TocRequest::GetInfo => TocReply::Info {
                    info: TocInfo {
                        count: self.items.len() as u16,
                        crc32: self.crc32,
                    },
                    limits: self.limits,
                },
                TocRequest::GetItem { id } => {
                    self.item_requests += 1;
                    if self.never.contains(&id) {
                        return None;
                    }
                    if let Some(pos) = self.drop_once.iter().position(|&d| d == id) {
                        self.drop_once.remove(pos);
                        return None;
                    }
                    match self.items.get(id as usize) {
                        Some(item) => TocReply::Item(item.clone()),
                        None => TocReply::NoSuchItem,
                    }
                }
            };
            Some(reply.encode_on(self.port))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::FakeTocServer;
    use super::*;
    use proptest::prelude::*;

    fn items(n: u16) -> Vec<TocItem> {
        (0..n)
            .map(|i| TocItem::new(i, 0x08, "grp", &format!("v{i}")).unwrap())
            .collect()
    }

    /// Run a fetcher against a server over virtual time until it finishes.
    fn run(
        fetcher: &mut TocFetcher,
        server: &mut FakeTocServer,
        cache: &mut dyn TocCache,
    ) -> (Result<TocOutcome, TocError>, usize) {
        let mut now = Timestamp::ZERO;
        let mut step = fetcher.start(now);
        let mut sent = 0;
        for _ in 0..10_000 {
            let mut queue: Vec<Packet> = std::mem::take(&mut step.send);
            while let Some(p) = queue.first().copied() {
                queue.remove(0);
                sent += 1;
                if let Some(reply) = server.answer(&p) {
                    let s = fetcher.handle(&reply, now, cache);
                    queue.extend(s.send);
                }
            }
            if let Some(out) = fetcher.take_outcome() {
                return (out, sent);
            }
            now = fetcher.deadline().expect("running fetcher has a deadline");
            step = fetcher.poll(now);
            if let Some(out) = fetcher.take_outcome() {
                return (out, sent);
            }
        }
        panic!("fetcher never finished");
    }

    #[test]
    fn golden_requests() {
        assert_eq!(TocRequest::GetInfo.encode_on(2).to_vec(), [0x2C, 0x03]);
        assert_eq!(
            TocRequest::GetItem { id: 0x0123 }.encode_on(5).to_vec(),
            [0x5C, 0x02, 0x23, 0x01]
        );
    }

    #[test]
    fn golden_replies() {
        let info = TocInfo {
            count: 0x0102,
            crc32: 0xAABBCCDD,
        };
        let param = TocReply::Info { info, limits: None }.encode_on(2);
        assert_eq!(
            param.to_vec(),
            [0x2C, 0x03, 0x02, 0x01, 0xDD, 0xCC, 0xBB, 0xAA]
        );
        let log = TocReply::Info {
            info,
            limits: Some(LogLimits {
                max_blocks: 16,
                max_ops: 128,
            }),
        }
        .encode_on(5);
        assert_eq!(
            log.to_vec(),
            [0x5C, 0x03, 0x02, 0x01, 0xDD, 0xCC, 0xBB, 0xAA, 16, 128]
        );
        let item = TocItem::new(4, 0x08, "pm", "vbat").unwrap();
        let p = TocReply::Item(item.clone()).encode_on(5);
        assert_eq!(
            p.to_vec(),
            [
                0x5C, 0x02, 0x04, 0x00, 0x08, b'p', b'm', 0, b'v', b'b', b'a', b't', 0
            ]
        );
        // Firmware: size = 4 + 2 + strlen(group) + strlen(name).
        assert_eq!(p.data_len(), 4 + 2 + 2 + 4);
        assert_eq!(TocReply::NoSuchItem.encode_on(2).to_vec(), [0x2C, 0x02]);
        assert_eq!(
            TocReply::decode_data(p.data(), 5, true, "t").unwrap(),
            TocReply::Item(item)
        );
    }

    #[test]
    fn decode_rejects_wrong_lengths() {
        // A log-layout info reply is two bytes too long for the param layout.
        let data = [0x03, 1, 0, 0, 0, 0, 0, 16, 128];
        assert!(TocReply::decode_data(&data, 2, false, "t").is_err());
        assert!(TocReply::decode_data(&data, 5, true, "t").is_ok());
        assert!(TocReply::decode_data(&data[..7], 5, true, "t").is_err());
        assert!(matches!(
            TocRequest::decode_data(&[0x09], 2, "t"),
            Err(DecodeError::UnknownType { byte: 9, .. })
        ));
        // name without NUL
        assert!(TocReply::decode_data(&[2, 0, 0, 8, b'a', 0, b'b'], 2, false, "t").is_err());
    }

    #[test]
    fn item_names_are_bounded() {
        assert!(TocItem::new(0, 0, &"g".repeat(12), &"n".repeat(12)).is_ok());
        assert!(matches!(
            TocItem::new(0, 0, &"g".repeat(12), &"n".repeat(13)),
            Err(TocItemError::TooLong { len: 25, .. })
        ));
        assert_eq!(TocItem::new(0, 0, "a\0", "b"), Err(TocItemError::Nul));
    }

    #[test]
    fn toc_lookup() {
        let toc = Toc::new(vec![
            TocItem::new(0, 0x08, "stabilizer", "estimator").unwrap(),
            TocItem::new(1, 0x06, "pid", "kp").unwrap(),
        ]);
        assert_eq!(toc.len(), 2);
        assert_eq!(toc.id_of("pid.kp"), Some(1));
        assert_eq!(toc.find("stabilizer.estimator").map(|i| i.id()), Some(0));
        assert_eq!(toc.get(1).map(|i| i.full_name()), Some("pid.kp".into()));
        assert!(toc.find("pid").is_none());
        // Replacing id 1 with a new name drops the old name.
        let toc = Toc::new(vec![
            TocItem::new(1, 0x06, "pid", "kp").unwrap(),
            TocItem::new(1, 0x06, "pid", "ki").unwrap(),
        ]);
        assert!(toc.find("pid.kp").is_none());
        assert_eq!(toc.id_of("pid.ki"), Some(1));
        assert_eq!(toc.len(), 1);
    }

    #[test]
    fn download_then_cache_hit() {
        let mut cache = MemoryTocCache::new();
        let mut server = FakeTocServer::new(2, items(23), 0x1234_5678);
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        let (out, _) = run(&mut f, &mut server, &mut cache);
        let out = out.unwrap();
        assert!(!out.from_cache);
        assert_eq!(out.toc.len(), 23);
        assert_eq!(out.toc.id_of("grp.v22"), Some(22));
        assert_eq!(server.item_requests, 23);
        assert_eq!(cache.len(), 1);

        let mut server2 = FakeTocServer::new(2, items(23), 0x1234_5678);
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        let (out2, sent) = run(&mut f, &mut server2, &mut cache);
        let out2 = out2.unwrap();
        assert!(out2.from_cache);
        assert_eq!(out2.toc, out.toc);
        assert_eq!(server2.item_requests, 0, "cache hit must not download");
        assert_eq!(sent, 1, "only the info request");
    }

    #[test]
    fn window_one_matches_cflib_order() {
        let mut server = FakeTocServer::new(5, items(3), 1);
        server.limits = Some(LogLimits {
            max_blocks: 16,
            max_ops: 128,
        });
        let cfg = TocFetcherConfig {
            window: 1,
            ..Default::default()
        };
        let mut f = TocFetcher::new(5, true, cfg);
        let now = Timestamp::ZERO;
        let s = f.start(now);
        assert_eq!(s.send, vec![TocRequest::GetInfo.encode_on(5)]);
        let reply = server.answer(&s.send[0]).unwrap();
        let s = f.handle(&reply, now, &mut NoTocCache);
        assert_eq!(s.send, vec![TocRequest::GetItem { id: 0 }.encode_on(5)]);
        let out = run(&mut f, &mut server, &mut NoTocCache).0.unwrap();
        assert_eq!(
            out.limits,
            Some(LogLimits {
                max_blocks: 16,
                max_ops: 128
            })
        );
    }

    #[test]
    fn lost_replies_are_retried() {
        let mut server = FakeTocServer::new(2, items(10), 7);
        server.drop_once = vec![0, 3, 9];
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        let out = run(&mut f, &mut server, &mut NoTocCache).0.unwrap();
        assert_eq!(out.toc.len(), 10);
        assert_eq!(server.item_requests, 13);
    }

    #[test]
    fn silent_item_fails_naming_the_id() {
        let mut server = FakeTocServer::new(2, items(10), 7);
        server.never = vec![6];
        let cfg = TocFetcherConfig {
            retry: RetryPolicy {
                timeout: Duration::from_millis(10),
                max_retries: 2,
            },
            window: 2,
        };
        let mut f = TocFetcher::new(2, false, cfg);
        let err = run(&mut f, &mut server, &mut NoTocCache).0.unwrap_err();
        assert_eq!(
            err,
            TocError::ItemTimeout {
                port: 2,
                id: 6,
                retries: 2
            }
        );
        assert!(err.to_string().contains("item 6"));
    }

    #[test]
    fn silent_crazyflie_fails_info() {
        let cfg = TocFetcherConfig {
            retry: RetryPolicy {
                timeout: Duration::from_millis(10),
                max_retries: 3,
            },
            window: 1,
        };
        let mut f = TocFetcher::new(5, true, cfg);
        let mut now = Timestamp::ZERO;
        let mut sent = f.start(now).send.len();
        while f.take_outcome().is_none() {
            now = f.deadline().unwrap();
            sent += f.poll(now).send.len();
            if !f.is_running() {
                break;
            }
        }
        assert_eq!(sent, 4, "one request and three retries");
        assert!(!f.is_running());
    }

    #[test]
    fn short_toc_fails() {
        // The server claims 5 items but only has 3.
        let mut server = FakeTocServer::new(2, items(3), 7);
        let cfg = TocFetcherConfig {
            window: 1,
            ..Default::default()
        };
        let mut f = TocFetcher::new(2, false, cfg);
        let now = Timestamp::ZERO;
        f.start(now);
        let info = TocReply::Info {
            info: TocInfo { count: 5, crc32: 7 },
            limits: None,
        }
        .encode_on(2);
        let mut queue = f.handle(&info, now, &mut NoTocCache).send;
        while let Some(p) = queue.pop() {
            let reply = server.answer(&p).unwrap();
            queue.extend(f.handle(&reply, now, &mut NoTocCache).send);
        }
        assert_eq!(
            f.take_outcome(),
            Some(Err(TocError::NoSuchItem {
                port: 2,
                id: 3,
                count: 5
            }))
        );
    }

    #[test]
    fn cache_entry_of_wrong_size_is_ignored() {
        let mut cache = MemoryTocCache::new();
        cache.put(7, &Toc::new(items(2)));
        let mut server = FakeTocServer::new(2, items(4), 7);
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        let out = run(&mut f, &mut server, &mut cache).0.unwrap();
        assert!(!out.from_cache);
        assert_eq!(out.toc.len(), 4);
        assert_eq!(cache.get(7).map(|t| t.len()), Some(4));
    }

    #[test]
    fn empty_toc_finishes_after_info() {
        let mut server = FakeTocServer::new(2, vec![], 0);
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        let (out, sent) = run(&mut f, &mut server, &mut NoTocCache);
        assert!(out.unwrap().toc.is_empty());
        assert_eq!(sent, 1);
    }

    #[test]
    fn foreign_packets_are_ignored() {
        let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
        f.start(Timestamp::ZERO);
        let other = TocReply::Info {
            info: TocInfo { count: 0, crc32: 0 },
            limits: None,
        };
        // Right layout, wrong port, then wrong channel.
        f.handle(&other.encode_on(5), Timestamp::ZERO, &mut NoTocCache);
        f.handle(
            &Packet::new(2, 1, &[3, 0, 0, 0, 0, 0, 0]).unwrap(),
            Timestamp::ZERO,
            &mut NoTocCache,
        );
        assert!(f.is_running());
        assert!(f.take_outcome().is_none());
    }

    proptest! {
        #[test]
        fn decoders_never_panic(data in proptest::collection::vec(any::<u8>(), 0..=30)) {
            let _ = TocRequest::decode_data(&data, 2, "t");
            let _ = TocReply::decode_data(&data, 2, false, "t");
            let _ = TocReply::decode_data(&data, 5, true, "t");
            let mut f = TocFetcher::new(2, false, TocFetcherConfig::default());
            f.start(Timestamp::ZERO);
            if let Ok(p) = Packet::new(2, 0, &data) {
                f.handle(&p, Timestamp::ZERO, &mut NoTocCache);
            }
        }

        #[test]
        fn round_trips(id in any::<u16>(), ty in any::<u8>(), count in any::<u16>(), crc in any::<u32>(),
                       g in "[a-zA-Z0-9_]{0,12}", n in "[a-zA-Z0-9_]{0,12}", mb in any::<u8>(), mo in any::<u8>()) {
            for req in [TocRequest::GetInfo, TocRequest::GetItem { id }] {
                let p = req.encode_on(2);
                prop_assert_eq!(TocRequest::decode_data(p.data(), 2, "t").unwrap(), req);
            }
            let item = TocItem::new(id, ty, &g, &n).unwrap();
            let info = TocInfo { count, crc32: crc };
            for (reply, wl) in [
                (TocReply::Item(item), false),
                (TocReply::NoSuchItem, false),
                (TocReply::Info { info, limits: None }, false),
                (TocReply::Info { info, limits: Some(LogLimits { max_blocks: mb, max_ops: mo }) }, true),
            ] {
                let p = reply.encode_on(5);
                prop_assert_eq!(TocReply::decode_data(p.data(), 5, wl, "t").unwrap(), reply);
            }
        }
    }
}
