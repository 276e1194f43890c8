//! Sans-IO OptiTrack NatNet codec: command-channel messages and frames of data.
//!
//! Supported bitstream versions: **3.0, 3.1, 4.0, 4.1** (Motive 2.x and 3.x). All integers and
//! floats are little-endian. Every message starts with a 4-byte header: `u16` message id,
//! `u16` payload byte count. Layouts follow NaturalPoint's PacketClient from NatNet SDK 4.1
//! (whoenig/NatNetSDKCrossplatform: samples/PacketClient/PacketClient.cpp) and the vendor
//! Python sample (natnetsdk 4.1.1: NatNetClient.py); the tables are in
//! `shared/docs/mocap-protocols.md` §2.
//!
//! Version gates that matter:
//! * 4.1 adds an `i32` byte size after every frame-section count and after every data
//!   description's type; [`decode_frame`] uses it to skip sections it does not decode
//!   (skeletons, assets, force plates, devices) and to check the ones it does.
//! * 4.1 adds the two precision (PTP) timestamp words to the frame suffix; 4.0 does **not**
//!   have them (the vendor C++ sample's rule; the vendor Python sample reads them for 4.0 too,
//!   which is wrong).
//! * 4.0 adds marker names to rigid-body descriptions in MODELDEF.
//!
//! Decoding is strict: the header's byte count must match the datagram, the frame's end tag
//! must be 0, and no byte may be left over. Errors carry the byte offset from the start of the
//! datagram (header included).

use std::collections::BTreeMap;
use std::fmt;
use std::net::Ipv4Addr;
use std::time::Duration;

use streamline_core::pose::{BodyPose, NamedPose, PoseFrame, Quaternion, Vec3};
use streamline_core::{FrameTransform, Timestamp};

use crate::error::DecodeError;
use crate::wire::{Endian, Reader, Writer, fixed_str};

/// Default command port (UDP) of a NatNet server.
pub const COMMAND_PORT: u16 = 1510;
/// Default data port (UDP) of a NatNet server.
pub const DATA_PORT: u16 = 1511;
/// Default multicast group of Motive.
pub const DEFAULT_MULTICAST_GROUP: Ipv4Addr = Ipv4Addr::new(239, 255, 42, 99);
/// Bytes of the message header.
pub const HEADER_LEN: usize = 4;

/// Message id: client asks to connect (NAT_CONNECT).
pub const NAT_CONNECT: u16 = 0;
/// Message id: server information, reply to connect and discovery (NAT_SERVERINFO).
pub const NAT_SERVERINFO: u16 = 1;
/// Message id: text command request (NAT_REQUEST).
pub const NAT_REQUEST: u16 = 2;
/// Message id: reply to a request (NAT_RESPONSE).
pub const NAT_RESPONSE: u16 = 3;
/// Message id: ask for model definitions (NAT_REQUEST_MODELDEF).
pub const NAT_REQUEST_MODELDEF: u16 = 4;
/// Message id: model definitions (NAT_MODELDEF).
pub const NAT_MODELDEF: u16 = 5;
/// Message id: ask for one frame (NAT_REQUEST_FRAMEOFDATA).
pub const NAT_REQUEST_FRAMEOFDATA: u16 = 6;
/// Message id: a frame of mocap data (NAT_FRAMEOFDATA).
pub const NAT_FRAMEOFDATA: u16 = 7;
/// Message id: a text message (NAT_MESSAGESTRING).
pub const NAT_MESSAGESTRING: u16 = 8;
/// Message id: disconnect (NAT_DISCONNECT).
pub const NAT_DISCONNECT: u16 = 9;
/// Message id: unicast keep-alive from the client (NAT_KEEPALIVE).
pub const NAT_KEEPALIVE: u16 = 10;
/// Message id: the server dropped a silent unicast client (NAT_DISCONNECTBYTIMEOUT).
pub const NAT_DISCONNECTBYTIMEOUT: u16 = 11;
/// Message id: clock-sync request (NAT_ECHOREQUEST).
pub const NAT_ECHOREQUEST: u16 = 12;
/// Message id: clock-sync reply (NAT_ECHORESPONSE).
pub const NAT_ECHORESPONSE: u16 = 13;
/// Message id: broadcast discovery (NAT_DISCOVERY) — never sent by this crate.
pub const NAT_DISCOVERY: u16 = 14;
/// Message id: the server did not understand a request (decimal 100 on the wire).
pub const NAT_UNRECOGNIZED_REQUEST: u16 = 100;

/// A four-part version `major.minor.build.revision` as sent on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Version {
    /// major version
    pub major: u8,
    /// minor version
    pub minor: u8,
    /// build number
    pub build: u8,
    /// revision
    pub revision: u8,
}

impl Version {
    /// NatNet 3.0.0.0 (Motive 2.x).
    pub const V3_0: Version = Version::new(3, 0, 0, 0);
    /// NatNet 3.1.0.0.
    pub const V3_1: Version = Version::new(3, 1, 0, 0);
    /// NatNet 4.0.0.0 (Motive 3.0).
    pub const V4_0: Version = Version::new(4, 0, 0, 0);
    /// NatNet 4.1.0.0 (Motive 3.1).
    pub const V4_1: Version = Version::new(4, 1, 0, 0);

    /// A version from its parts.
    pub const fn new(major: u8, minor: u8, build: u8, revision: u8) -> Version {
        Version {
            major,
            minor,
            build,
            revision,
        }
    }

    /// Whether this is at least `major.minor`.
    pub const fn at_least(self, major: u8, minor: u8) -> bool {
        self.major > major || (self.major == major && self.minor >= minor)
    }

    /// Whether this crate decodes frames of this bitstream version.
    pub const fn is_supported(self) -> bool {
        matches!((self.major, self.minor), (3, 0) | (3, 1) | (4, 0) | (4, 1))
    }

    fn read(r: &mut Reader<'_>) -> Result<Version, DecodeError> {
        let [a, b, c, d] = r.array::<4>()?;
        Ok(Version::new(a, b, c, d))
    }

    fn sized(self) -> bool {
        self.at_least(4, 1)
    }
}

impl fmt::Display for Version {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}.{}.{}.{}",
            self.major, self.minor, self.build, self.revision
        )
    }
}

/// NAT_CONNECT (and NAT_DISCOVERY) payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connect {
    /// client application name
    pub app_name: String,
    /// client application version
    pub app_version: Version,
    /// NatNet version the client speaks
    pub natnet_version: Version,
    /// 4.x connection options: subscribed-data-only flag and requested bitstream version
    pub options: Option<(bool, Version)>,
}

/// NAT_SERVERINFO payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    /// server application name (`Motive`)
    pub app_name: String,
    /// server application version
    pub app_version: Version,
    /// NatNet bitstream version: selects the frame layout
    pub natnet_version: Version,
    /// high-resolution clock frequency, ticks per second (NatNet 3+)
    pub clock_frequency_hz: Option<u64>,
    /// UDP data port (NatNet 3+)
    pub data_port: Option<u16>,
    /// whether the server streams multicast (NatNet 3+)
    pub multicast: Option<bool>,
    /// multicast group (NatNet 3+)
    pub multicast_group: Option<Ipv4Addr>,
}

/// One data description of NAT_MODELDEF.
#[derive(Debug, Clone, PartialEq)]
pub enum DataDescription {
    /// marker set (type 0)
    MarkerSet {
        /// marker set name
        name: String,
        /// marker names
        markers: Vec<String>,
    },
    /// rigid body (type 1)
    RigidBody {
        /// rigid-body name, the name poses are published under
        name: String,
        /// streaming id, as in frames
        id: i32,
        /// parent id, -1 for none
        parent_id: i32,
        /// offset from the parent, metres, mocap frame
        offset: [f32; 3],
        /// marker positions in the body frame, metres (NatNet 3+)
        markers: Vec<[f32; 3]>,
    },
    /// skeleton (type 2): its name, id and the rigid bodies (segments) it is made of
    Skeleton {
        /// skeleton name
        name: String,
        /// skeleton id
        id: i32,
        /// segment rigid bodies, as `(id, name)`
        segments: Vec<(i32, String)>,
    },
    /// camera (type 5)
    Camera {
        /// camera name
        name: String,
        /// position, metres, mocap frame
        position: [f32; 3],
        /// orientation quaternion x, y, z, w, mocap frame
        orientation: [f32; 4],
    },
    /// any other type (force plate, device, asset); only skippable in 4.1
    Other {
        /// the data-set type
        kind: i32,
    },
}

/// NAT_MODELDEF payload.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelDef {
    /// the descriptions decoded, in wire order
    pub descriptions: Vec<DataDescription>,
    /// before 4.1 a description of a type this decoder does not parse (force plate, device,
    /// asset) cannot be skipped; decoding stops there and this holds its datagram
    /// offset. The descriptions before it are complete.
    pub stopped_at: Option<usize>,
}

impl ModelDef {
    /// Rigid-body streaming id to name (skeleton segments included).
    pub fn rigid_body_names(&self) -> BTreeMap<i32, String> {
        let mut m = BTreeMap::new();
        for d in &self.descriptions {
            match d {
                DataDescription::RigidBody { name, id, .. } => {
                    m.insert(*id, name.clone());
                }
                DataDescription::Skeleton { segments, .. } => {
                    for (id, name) in segments {
                        m.entry(*id).or_insert_with(|| name.clone());
                    }
                }
                _ => {}
            }
        }
        m
    }
}

/// A rigid body in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody {
    /// streaming id (name via MODELDEF)
    pub id: i32,
    /// position, metres, mocap frame (Motive: y up unless set otherwise)
    pub position: [f32; 3],
    /// orientation quaternion, x, y, z, w
    pub orientation: [f32; 4],
    /// mean marker error, metres
    pub mean_error: f32,
    /// parameter bits; bit 0 = tracking valid
    pub params: i16,
}

impl RigidBody {
    /// Whether Motive tracked the body in this frame (params bit 0).
    pub fn tracking_valid(&self) -> bool {
        self.params & 0x01 != 0
    }
}

/// A labeled marker in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabeledMarker {
    /// packed id: high 16 bits model id, low 16 bits marker id
    pub id: i32,
    /// position, metres, mocap frame
    pub position: [f32; 3],
    /// marker size (diameter), metres
    pub size: f32,
    /// parameter bits: 0 occluded, 1 point-cloud solved, 2 model solved
    pub params: i16,
    /// residual, metres
    pub residual: f32,
}

impl LabeledMarker {
    /// The model (rigid body) id the marker belongs to; 0 for unlabeled.
    pub fn model_id(&self) -> u16 {
        ((self.id as u32) >> 16) as u16
    }
    /// The marker id within its model.
    pub fn marker_id(&self) -> u16 {
        (self.id as u32 & 0xffff) as u16
    }
    /// Whether the marker was occluded (params bit 0).
    pub fn occluded(&self) -> bool {
        self.params & 0x01 != 0
    }
    /// Whether the marker position was solved from the point cloud (params bit 1).
    pub fn point_cloud_solved(&self) -> bool {
        self.params & 0x02 != 0
    }
    /// Whether the marker position was filled in from the model (params bit 2).
    pub fn model_solved(&self) -> bool {
        self.params & 0x04 != 0
    }
}

/// A named marker set in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerSet {
    /// marker set name
    pub name: String,
    /// marker positions, metres, mocap frame
    pub markers: Vec<[f32; 3]>,
}

/// A skeleton in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    /// skeleton id
    pub id: i32,
    /// its segments
    pub rigid_bodies: Vec<RigidBody>,
}

/// The frame suffix: time codes and time stamps.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameTiming {
    /// packed SMPTE timecode
    pub timecode: u32,
    /// timecode subframe
    pub timecode_subframe: u32,
    /// Motive's software time stamp, seconds since it started
    pub timestamp_s: f64,
    /// camera mid-exposure, ticks of the SERVERINFO clock
    pub camera_mid_exposure: u64,
    /// camera data received by Motive, ticks
    pub camera_data_received: u64,
    /// frame transmitted, ticks
    pub transmit: u64,
    /// precision (PTP) time stamp `(seconds, fraction)`, 4.1+ only
    pub precision: Option<(u32, u32)>,
}

impl FrameTiming {
    /// Motive's latency from mid-exposure to transmission, given the SERVERINFO clock
    /// frequency; `None` if it is unknown, zero, the ticks go backwards, or the result does
    /// not fit a `Duration` (the ticks and the frequency come off the network: `u64::MAX`
    /// ticks of a 1 Hz clock must not panic).
    pub fn latency(&self, clock_frequency_hz: Option<u64>) -> Option<Duration> {
        let f = clock_frequency_hz.filter(|&f| f > 0)?;
        let ticks = self.transmit.checked_sub(self.camera_mid_exposure)?;
        Duration::try_from_secs_f64(ticks as f64 / f as f64).ok()
    }
}

/// A decoded NAT_FRAMEOFDATA.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// frame number
    pub frame_number: i32,
    /// marker sets
    pub marker_sets: Vec<MarkerSet>,
    /// legacy unlabeled ("other") markers, metres
    pub other_markers: Vec<[f32; 3]>,
    /// rigid bodies
    pub rigid_bodies: Vec<RigidBody>,
    /// skeletons (decoded before 4.1; in 4.1 only counted and skipped by size)
    pub skeletons: Vec<Skeleton>,
    /// number of skeletons in the frame
    pub skeleton_count: usize,
    /// number of assets (4.1), skipped by size
    pub asset_count: usize,
    /// labeled markers
    pub labeled_markers: Vec<LabeledMarker>,
    /// number of force plates (content skipped)
    pub force_plate_count: usize,
    /// number of devices (content skipped)
    pub device_count: usize,
    /// time codes and stamps
    pub timing: FrameTiming,
    /// frame parameter bits: 0 recording, 1 tracked models changed
    pub params: i16,
}

impl Frame {
    /// Convert to a [`PoseFrame`]: bodies named from `names` (unknown ids become `#<id>`),
    /// positions converted by `transform`, received at `received`.
    ///
    /// One frame holds at most what its datagram does (38 bytes a body: about 1700 in 64 KiB),
    /// but every frame may name new ids; the [`PoseTable`](streamline_core::pose::PoseTable)
    /// it is published into keeps at most [`MAX_BODIES`](streamline_core::pose::MAX_BODIES)
    /// distinct bodies and counts the poses of any further ones as refused.
    pub fn to_pose_frame(
        &self,
        names: &BTreeMap<i32, String>,
        transform: FrameTransform,
        clock_frequency_hz: Option<u64>,
        received: Timestamp,
    ) -> PoseFrame {
        let frame = u64::try_from(self.frame_number).ok();
        let latency = self.timing.latency(clock_frequency_hz);
        let bodies = self
            .rigid_bodies
            .iter()
            .map(|rb| {
                let [x, y, z] = rb.position;
                let [qx, qy, qz, qw] = rb.orientation;
                let mut pose = BodyPose {
                    position: Vec3::new(f64::from(x), f64::from(y), f64::from(z)),
                    orientation: Quaternion::new(
                        f64::from(qx),
                        f64::from(qy),
                        f64::from(qz),
                        f64::from(qw),
                    ),
                    mocap_time_s: self.timing.timestamp_s,
                    received,
                    frame,
                    tracked: rb.tracking_valid(),
                    mean_error_m: Some(f64::from(rb.mean_error)),
                    mocap_latency: latency,
                };
                transform.apply(&mut pose);
                NamedPose {
                    name: names
                        .get(&rb.id)
                        .cloned()
                        .unwrap_or_else(|| format!("#{}", rb.id)),
                    sensor: 0,
                    pose,
                }
            })
            .collect();
        PoseFrame {
            received,
            frame,
            mocap_time_s: self.timing.timestamp_s,
            bodies,
        }
    }
}

/// Any NatNet message.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// NAT_CONNECT
    Connect(Connect),
    /// NAT_SERVERINFO
    ServerInfo(ServerInfo),
    /// NAT_REQUEST: the command text
    Request(String),
    /// NAT_RESPONSE: raw payload (4 bytes = an int or float result, else a string)
    Response(Vec<u8>),
    /// NAT_REQUEST_MODELDEF
    RequestModelDef,
    /// NAT_MODELDEF
    ModelDef(ModelDef),
    /// NAT_REQUEST_FRAMEOFDATA
    RequestFrame,
    /// NAT_FRAMEOFDATA
    Frame(Box<Frame>),
    /// NAT_MESSAGESTRING
    MessageString(String),
    /// NAT_DISCONNECT
    Disconnect,
    /// NAT_KEEPALIVE
    KeepAlive,
    /// NAT_DISCONNECTBYTIMEOUT
    DisconnectByTimeout,
    /// NAT_ECHOREQUEST: the client's time stamp
    EchoRequest(u64),
    /// NAT_ECHORESPONSE
    EchoResponse {
        /// the client's time stamp, echoed
        request: u64,
        /// the server's time stamp, ticks of its clock
        server: u64,
    },
    /// NAT_DISCOVERY
    Discovery(Connect),
    /// NAT_UNRECOGNIZED_REQUEST (its body is uninitialised memory in practice, not kept)
    UnrecognizedRequest,
    /// any other id
    Other {
        /// message id
        id: u16,
        /// payload bytes
        payload: Vec<u8>,
    },
}

/// Split a datagram into message id and payload, checking the byte count.
pub fn split_header(datagram: &[u8]) -> Result<(u16, &[u8]), DecodeError> {
    let mut r = Reader::new(datagram, Endian::Little, "NatNet header");
    let id = r.u16()?;
    let n = usize::from(r.u16()?);
    let payload = r.bytes(n).map_err(|_| DecodeError::Invalid {
        what: "NatNet header",
        offset: 2,
        reason: format!(
            "payload count {n} but {} bytes follow",
            datagram.len() - HEADER_LEN
        ),
    })?;
    r.finish()?;
    Ok((id, payload))
}

/// Decode one datagram; `version` is the server's bitstream version (from SERVERINFO), used for
/// frames and model definitions.
pub fn decode(datagram: &[u8], version: Version) -> Result<Message, DecodeError> {
    let (id, payload) = split_header(datagram)?;
    let mut r = Reader::new(datagram, Endian::Little, "NatNet message");
    r.skip(HEADER_LEN)?;
    let msg = match id {
        NAT_CONNECT => Message::Connect(connect_body(&mut r, "NAT_CONNECT")?),
        NAT_DISCOVERY => Message::Discovery(connect_body(&mut r, "NAT_DISCOVERY")?),
        NAT_SERVERINFO => Message::ServerInfo(server_info_body(&mut r)?),
        NAT_REQUEST => {
            r.context("NAT_REQUEST");
            let s = r.cstr()?;
            r.finish()?;
            Message::Request(s)
        }
        NAT_RESPONSE => Message::Response(payload.to_vec()),
        NAT_REQUEST_MODELDEF => empty(&r, "NAT_REQUEST_MODELDEF", Message::RequestModelDef)?,
        NAT_MODELDEF => Message::ModelDef(modeldef_body(&mut r, version)?),
        NAT_REQUEST_FRAMEOFDATA => empty(&r, "NAT_REQUEST_FRAMEOFDATA", Message::RequestFrame)?,
        NAT_FRAMEOFDATA => Message::Frame(Box::new(frame_body(&mut r, version)?)),
        NAT_MESSAGESTRING => {
            r.context("NAT_MESSAGESTRING");
            Message::MessageString(r.cstr()?)
        }
        NAT_DISCONNECT => Message::Disconnect,
        NAT_KEEPALIVE => empty(&r, "NAT_KEEPALIVE", Message::KeepAlive)?,
        NAT_DISCONNECTBYTIMEOUT => Message::DisconnectByTimeout,
        NAT_ECHOREQUEST => {
            r.context("NAT_ECHOREQUEST");
            let t = r.u64()?;
            r.finish()?;
            Message::EchoRequest(t)
        }
        NAT_ECHORESPONSE => {
            r.context("NAT_ECHORESPONSE");
            let request = r.u64()?;
            let server = r.u64()?;
            r.finish()?;
            Message::EchoResponse { request, server }
        }
        NAT_UNRECOGNIZED_REQUEST => Message::UnrecognizedRequest,
        id => Message::Other {
            id,
            payload: payload.to_vec(),
        },
    };
    Ok(msg)
}

/// Decode a datagram that must be a NAT_FRAMEOFDATA.
pub fn decode_frame(datagram: &[u8], version: Version) -> Result<Frame, DecodeError> {
    let (id, _) = split_header(datagram)?;
    if id != NAT_FRAMEOFDATA {
        return Err(DecodeError::Invalid {
            what: "NAT_FRAMEOFDATA",
            offset: 0,
            reason: format!("message id {id}, not {NAT_FRAMEOFDATA}"),
        });
    }
    let mut r = Reader::new(datagram, Endian::Little, "NAT_FRAMEOFDATA");
    r.skip(HEADER_LEN)?;
    frame_body(&mut r, version)
}

fn empty(r: &Reader<'_>, what: &'static str, m: Message) -> Result<Message, DecodeError> {
    let mut r = r.clone();
    r.context(what);
    r.finish()?;
    Ok(m)
}

fn connect_body(r: &mut Reader<'_>, what: &'static str) -> Result<Connect, DecodeError> {
    r.context(what);
    // An empty NAT_CONNECT is what libmotioncapture sends, and Motive accepts it.
    if r.remaining() == 0 {
        return Ok(Connect {
            app_name: String::new(),
            app_version: Version::default(),
            natnet_version: Version::default(),
            options: None,
        });
    }
    let app_name = fixed_str(r.bytes(256)?);
    let app_version = Version::read(r)?;
    let natnet_version = Version::read(r)?;
    let options = if r.remaining() >= 5 {
        let flag = r.u8()? != 0;
        Some((flag, Version::read(r)?))
    } else {
        None
    };
    // Real clients pad NAT_CONNECT differently (264, 271, 273 bytes); the rest is ignored.
    Ok(Connect {
        app_name,
        app_version,
        natnet_version,
        options,
    })
}

fn server_info_body(r: &mut Reader<'_>) -> Result<ServerInfo, DecodeError> {
    r.context("NAT_SERVERINFO");
    let app_name = fixed_str(r.bytes(256)?);
    let app_version = Version::read(r)?;
    let natnet_version = Version::read(r)?;
    let mut info = ServerInfo {
        app_name,
        app_version,
        natnet_version,
        clock_frequency_hz: None,
        data_port: None,
        multicast: None,
        multicast_group: None,
    };
    // NatNet 3 added these 15 bytes; read them whenever they are there so a 2.x server is still
    // recognised (and then refused by version, not ignored as garbage).
    if natnet_version.at_least(3, 0) || r.remaining() == 15 {
        info.clock_frequency_hz = Some(r.u64()?);
        info.data_port = Some(r.u16()?);
        info.multicast = Some(r.u8()? != 0);
        let [a, b, c, d] = r.array::<4>()?;
        info.multicast_group = Some(Ipv4Addr::new(a, b, c, d));
    }
    r.finish()?;
    Ok(info)
}

fn vec3(r: &mut Reader<'_>) -> Result<[f32; 3], DecodeError> {
    Ok([r.f32()?, r.f32()?, r.f32()?])
}

/// Per-entry minimum sizes bound the counts, so garbage cannot ask for huge allocations.
fn count(r: &mut Reader<'_>, min_entry: usize) -> Result<usize, DecodeError> {
    let max = r.remaining().saturating_sub(4) / min_entry.max(1);
    r.count(max)
}

fn modeldef_body(r: &mut Reader<'_>, version: Version) -> Result<ModelDef, DecodeError> {
    r.context("NAT_MODELDEF");
    check_version(r, version)?;
    let n = count(r, 4)?;
    let mut out = ModelDef::default();
    for _ in 0..n {
        let at = r.offset();
        let kind = r.i32()?;
        let size = if version.sized() {
            Some(r.count(r.remaining().saturating_sub(4))?)
        } else {
            None
        };
        let start = r.offset();
        let desc = match kind {
            0 => {
                let name = r.cstr()?;
                let m = count(r, 1)?;
                let markers = (0..m).map(|_| r.cstr()).collect::<Result<_, _>>()?;
                DataDescription::MarkerSet { name, markers }
            }
            1 => rigid_body_description(r, version)?,
            2 => {
                let name = r.cstr()?;
                let id = r.i32()?;
                let m = count(r, 1)?;
                let mut segments = Vec::with_capacity(m);
                for _ in 0..m {
                    if let DataDescription::RigidBody { name, id, .. } =
                        rigid_body_description(r, version)?
                    {
                        segments.push((id, name));
                    }
                }
                DataDescription::Skeleton { name, id, segments }
            }
            5 => DataDescription::Camera {
                name: r.cstr()?,
                position: vec3(r)?,
                orientation: [r.f32()?, r.f32()?, r.f32()?, r.f32()?],
            },
            kind => match size {
                Some(size) => {
                    r.skip(size)?;
                    DataDescription::Other { kind }
                }
                None => {
                    out.stopped_at = Some(at);
                    return Ok(out);
                }
            },
        };
        if let Some(size) = size {
            let used = r.offset() - start;
            if used != size {
                return Err(r.invalid(
                    at,
                    format!("description of type {kind} declares {size} bytes, decoded {used}"),
                ));
            }
        }
        out.descriptions.push(desc);
    }
    r.finish()?;
    Ok(out)
}

fn rigid_body_description(
    r: &mut Reader<'_>,
    version: Version,
) -> Result<DataDescription, DecodeError> {
    let name = r.cstr()?;
    let id = r.i32()?;
    let parent_id = r.i32()?;
    let offset = vec3(r)?;
    let n = count(r, 16)?;
    let mut markers = Vec::with_capacity(n);
    for _ in 0..n {
        markers.push(vec3(r)?);
    }
    r.skip(n * 4)?; // active labels
    if version.at_least(4, 0) {
        for _ in 0..n {
            r.cstr()?;
        }
    }
    Ok(DataDescription::RigidBody {
        name,
        id,
        parent_id,
        offset,
        markers,
    })
}

fn check_version(r: &Reader<'_>, version: Version) -> Result<(), DecodeError> {
    if version.is_supported() {
        Ok(())
    } else {
        Err(DecodeError::UnsupportedVersion {
            what: "NatNet bitstream",
            version: version.to_string(),
            offset: r.offset(),
        })
    }
}

/// A section: count, then in 4.1 its byte size; returns (count, size, offset after the size).
fn section(
    r: &mut Reader<'_>,
    version: Version,
    min_entry: usize,
) -> Result<(usize, Option<usize>, usize), DecodeError> {
    let n = count(r, min_entry)?;
    let size = if version.sized() {
        Some(r.count(r.remaining())?)
    } else {
        None
    };
    Ok((n, size, r.offset()))
}

fn check_size(
    r: &Reader<'_>,
    what: &'static str,
    size: Option<usize>,
    start: usize,
) -> Result<(), DecodeError> {
    if let Some(size) = size {
        let used = r.offset() - start;
        if used != size {
            return Err(DecodeError::Invalid {
                what,
                offset: start.saturating_sub(4),
                reason: format!("section size {size} but its entries take {used} bytes"),
            });
        }
    }
    Ok(())
}

fn rigid_body(r: &mut Reader<'_>) -> Result<RigidBody, DecodeError> {
    let id = r.i32()?;
    let position = vec3(r)?;
    let orientation = [r.f32()?, r.f32()?, r.f32()?, r.f32()?];
    let mean_error = r.f32()?;
    let params = r.i16()?;
    Ok(RigidBody {
        id,
        position,
        orientation,
        mean_error,
        params,
    })
}

/// Size of a rigid body entry in frames of NatNet 3+.
pub const RIGID_BODY_LEN: usize = 38;
const LABELED_MARKER_LEN: usize = 26;

/// Skip force plates or devices (same shape) when no section size is available.
fn skip_channels(r: &mut Reader<'_>, n: usize) -> Result<(), DecodeError> {
    for _ in 0..n {
        r.i32()?; // id
        let channels = count(r, 4)?;
        for _ in 0..channels {
            let frames = count(r, 4)?;
            r.skip(frames * 4)?;
        }
    }
    Ok(())
}

fn frame_body(r: &mut Reader<'_>, version: Version) -> Result<Frame, DecodeError> {
    r.context("NAT_FRAMEOFDATA");
    check_version(r, version)?;
    let mut f = Frame {
        frame_number: r.i32()?,
        ..Frame::default()
    };

    r.context("NAT_FRAMEOFDATA marker sets");
    let (n, size, start) = section(r, version, 5)?;
    for _ in 0..n {
        let name = r.cstr()?;
        let m = count(r, 12)?;
        let markers = (0..m).map(|_| vec3(r)).collect::<Result<_, _>>()?;
        f.marker_sets.push(MarkerSet { name, markers });
    }
    check_size(r, "NAT_FRAMEOFDATA marker sets", size, start)?;

    r.context("NAT_FRAMEOFDATA other markers");
    let (n, size, start) = section(r, version, 12)?;
    for _ in 0..n {
        f.other_markers.push(vec3(r)?);
    }
    check_size(r, "NAT_FRAMEOFDATA other markers", size, start)?;

    r.context("NAT_FRAMEOFDATA rigid bodies");
    let (n, size, start) = section(r, version, RIGID_BODY_LEN)?;
    f.rigid_bodies.reserve(n);
    for _ in 0..n {
        f.rigid_bodies.push(rigid_body(r)?);
    }
    check_size(r, "NAT_FRAMEOFDATA rigid bodies", size, start)?;

    r.context("NAT_FRAMEOFDATA skeletons");
    let (n, size, _) = section(r, version, 8)?;
    f.skeleton_count = n;
    match size {
        Some(size) => r.skip(size)?,
        None => {
            for _ in 0..n {
                let id = r.i32()?;
                let m = count(r, RIGID_BODY_LEN)?;
                let rigid_bodies = (0..m).map(|_| rigid_body(r)).collect::<Result<_, _>>()?;
                f.skeletons.push(Skeleton { id, rigid_bodies });
            }
        }
    }

    if version.sized() {
        r.context("NAT_FRAMEOFDATA assets");
        let (n, size, _) = section(r, version, 8)?;
        f.asset_count = n;
        r.skip(size.unwrap_or(0))?;
    }

    r.context("NAT_FRAMEOFDATA labeled markers");
    let (n, size, start) = section(r, version, LABELED_MARKER_LEN)?;
    for _ in 0..n {
        f.labeled_markers.push(LabeledMarker {
            id: r.i32()?,
            position: vec3(r)?,
            size: r.f32()?,
            params: r.i16()?,
            residual: r.f32()?,
        });
    }
    check_size(r, "NAT_FRAMEOFDATA labeled markers", size, start)?;

    r.context("NAT_FRAMEOFDATA force plates");
    let (n, size, _) = section(r, version, 8)?;
    f.force_plate_count = n;
    match size {
        Some(size) => r.skip(size)?,
        None => skip_channels(r, n)?,
    }

    r.context("NAT_FRAMEOFDATA devices");
    let (n, size, _) = section(r, version, 8)?;
    f.device_count = n;
    match size {
        Some(size) => r.skip(size)?,
        None => skip_channels(r, n)?,
    }

    r.context("NAT_FRAMEOFDATA suffix");
    f.timing.timecode = r.u32()?;
    f.timing.timecode_subframe = r.u32()?;
    f.timing.timestamp_s = r.f64()?;
    f.timing.camera_mid_exposure = r.u64()?;
    f.timing.camera_data_received = r.u64()?;
    f.timing.transmit = r.u64()?;
    if version.at_least(4, 1) {
        f.timing.precision = Some((r.u32()?, r.u32()?));
    }
    f.params = r.i16()?;
    let at = r.offset();
    let tag = r.i32()?;
    if tag != 0 {
        return Err(r.invalid(at, format!("end-of-data tag {tag}, must be 0")));
    }
    r.finish()?;
    Ok(f)
}

fn header(id: u16, payload: &[u8]) -> Vec<u8> {
    let mut w = Writer::new(Endian::Little);
    // Payloads we build are far below 64 KiB; clamp rather than wrap if a caller abuses it.
    w.u16(id)
        .u16(u16::try_from(payload.len()).unwrap_or(u16::MAX))
        .bytes(payload);
    w.into_vec()
}

/// Encode NAT_CONNECT as the NatNet 3 SDK sends it (264-byte body), plus the 4.x options
/// when `options` is given (requested bitstream version; 0.0.0.0 = the server's newest).
pub fn encode_connect(c: &Connect) -> Vec<u8> {
    let mut name = [0u8; 256];
    for (d, s) in name.iter_mut().zip(c.app_name.bytes().take(255)) {
        *d = s;
    }
    let mut w = Writer::new(Endian::Little);
    let v = |v: Version| [v.major, v.minor, v.build, v.revision];
    w.bytes(&name)
        .bytes(&v(c.app_version))
        .bytes(&v(c.natnet_version));
    if let Some((sub, bits)) = c.options {
        w.u8(u8::from(sub)).bytes(&v(bits));
    }
    header(NAT_CONNECT, &w.into_vec())
}

/// Encode an empty-bodied request (NAT_REQUEST_MODELDEF, NAT_KEEPALIVE, ...).
pub fn encode_empty(id: u16) -> Vec<u8> {
    header(id, &[])
}

/// Encode NAT_REQUEST with a command text (NUL appended).
pub fn encode_request(command: &str) -> Vec<u8> {
    let mut b = command.as_bytes().to_vec();
    b.push(0);
    header(NAT_REQUEST, &b)
}

/// Encode NAT_ECHOREQUEST with the client's time stamp.
pub fn encode_echo_request(t: u64) -> Vec<u8> {
    header(NAT_ECHOREQUEST, &t.to_le_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_gates() {
        assert!(Version::V4_1.sized());
        assert!(!Version::V4_0.sized());
        assert!(Version::V3_1.is_supported());
        assert!(!Version::new(2, 9, 0, 0).is_supported());
        assert!(!Version::new(4, 2, 0, 0).is_supported());
    }

    #[test]
    fn header_count_must_match() {
        let err = split_header(&[7, 0, 10, 0, 1, 2]).unwrap_err();
        assert!(err.to_string().contains("offset 2"), "{err}");
        assert!(matches!(
            split_header(&[7, 0, 0, 0, 1]),
            Err(DecodeError::Trailing { offset: 4, .. })
        ));
        assert!(matches!(
            split_header(&[7]),
            Err(DecodeError::Truncated { offset: 0, .. })
        ));
    }

    #[test]
    fn requests_encode_like_the_recorded_ones() {
        assert_eq!(encode_empty(NAT_REQUEST_MODELDEF), vec![4, 0, 0, 0]);
        assert_eq!(encode_echo_request(278_554_190).len(), 12);
        let c = Connect {
            app_name: "NatNetLib".into(),
            app_version: Version::V3_0,
            natnet_version: Version::V3_0,
            options: None,
        };
        let b = encode_connect(&c);
        assert_eq!(b.len(), 268);
        assert_eq!(decode(&b, Version::V3_0).unwrap(), Message::Connect(c));
        assert_eq!(
            decode(&encode_request("FrameRate"), Version::V3_0).unwrap(),
            Message::Request("FrameRate".into())
        );
    }

    #[test]
    fn unsupported_frame_version_is_an_error() {
        // frame number + nothing else: the version check comes first
        let d = header(NAT_FRAMEOFDATA, &[0; 4]);
        let err = decode(&d, Version::new(2, 9, 0, 0)).unwrap_err();
        assert!(
            matches!(err, DecodeError::UnsupportedVersion { offset: 4, .. }),
            "{err}"
        );
    }

    #[test]
    fn nonzero_end_tag_is_rejected_with_its_offset() {
        let mut w = Writer::new(Endian::Little);
        w.i32(5); // frame
        for _ in 0..7 {
            w.i32(0); // every section empty
        }
        w.u32(0).u32(0).f64(1.0).u64(0).u64(0).u64(0).i16(0).i32(1);
        let body = w.into_vec();
        let d = header(NAT_FRAMEOFDATA, &body);
        let err = decode_frame(&d, Version::V3_0).unwrap_err();
        assert_eq!(err.offset(), d.len() - 4, "{err}");
        let mut ok = d.clone();
        let n = ok.len();
        ok[n - 4] = 0;
        assert_eq!(decode_frame(&ok, Version::V3_0).unwrap().frame_number, 5);
    }

    /// A 4.1 frame with one rigid body whose section declares `rb_size` bytes.
    fn frame_41(rb_size: i32) -> Vec<u8> {
        let mut w = Writer::new(Endian::Little);
        w.i32(9); // frame number
        w.i32(0).i32(0); // marker sets: count, size
        w.i32(0).i32(0); // other markers
        w.i32(1).i32(rb_size); // rigid bodies
        w.i32(3)
            .f32(1.0)
            .f32(2.0)
            .f32(3.0)
            .f32(0.0)
            .f32(0.0)
            .f32(0.0)
            .f32(1.0)
            .f32(0.001)
            .i16(1);
        w.i32(1).i32(4).i32(-1); // skeletons: one, 4 opaque bytes, skipped by size
        w.i32(0).i32(0); // assets
        w.i32(0).i32(0); // labeled markers
        w.i32(0).i32(0); // force plates
        w.i32(0).i32(0); // devices
        w.u32(0)
            .u32(0)
            .f64(2.5)
            .u64(10)
            .u64(20)
            .u64(30)
            .u32(7)
            .u32(8)
            .i16(0)
            .i32(0);
        header(NAT_FRAMEOFDATA, &w.into_vec())
    }

    #[test]
    fn v41_sections_are_checked_and_skipped_by_size() {
        let f = decode_frame(&frame_41(38), Version::V4_1).unwrap();
        assert_eq!(f.rigid_bodies.len(), 1);
        assert_eq!(
            f.skeleton_count, 1,
            "opaque skeleton bytes skipped by their size"
        );
        assert_eq!(f.timing.precision, Some((7, 8)));
        let e = decode_frame(&frame_41(37), Version::V4_1).unwrap_err();
        // The size field of the rigid-body section is at 4 + 4 + 8 + 8 + 4.
        assert_eq!(e.offset(), 28, "{e}");
        assert!(e.to_string().contains("section size 37"), "{e}");
    }

    #[test]
    fn legacy_modeldef_stops_at_an_unparsed_type_keeping_names() {
        let mut w = Writer::new(Endian::Little);
        w.i32(2);
        w.i32(1)
            .bytes(b"cf1\0")
            .i32(4)
            .i32(-1)
            .f32(0.0)
            .f32(0.0)
            .f32(0.0)
            .i32(0);
        w.i32(3).bytes(&[0xAB; 12]); // a force plate: not parsed before 4.1
        let d = header(NAT_MODELDEF, &w.into_vec());
        let Message::ModelDef(m) = decode(&d, Version::V3_0).unwrap() else {
            panic!()
        };
        assert_eq!(
            m.rigid_body_names().get(&4).map(String::as_str),
            Some("cf1")
        );
        assert_eq!(m.stopped_at, Some(4 + 4 + 4 + 4 + 4 + 4 + 12 + 4));
    }

    #[test]
    fn pose_frames_name_bodies_and_mark_unknown_ids() {
        let f = decode_frame(&frame_41(38), Version::V4_1).unwrap();
        let names = BTreeMap::from([(1, "cf1".to_string())]);
        let p = f.to_pose_frame(
            &names,
            FrameTransform::Identity,
            Some(10),
            Timestamp::from_millis(7),
        );
        assert_eq!(p.bodies[0].name, "#3", "id 3 is not in MODELDEF");
        let b = p.bodies[0].pose;
        assert_eq!(
            (b.position, b.tracked, b.frame, b.received),
            (
                Vec3::new(1.0, 2.0, 3.0),
                true,
                Some(9),
                Timestamp::from_millis(7)
            )
        );
        assert_eq!(
            b.mocap_latency,
            Some(Duration::from_secs(2)),
            "(30 - 10) ticks at 10 Hz"
        );
        assert_eq!(b.mean_error_m, Some(f64::from(0.001f32)));
        let named = f.to_pose_frame(
            &BTreeMap::from([(3, "cf3".to_string())]),
            FrameTransform::YUpToZUp,
            None,
            Timestamp::ZERO,
        );
        assert_eq!(named.bodies[0].name, "cf3");
        assert_eq!(named.bodies[0].pose.position, Vec3::new(1.0, -3.0, 2.0));
        assert_eq!(named.bodies[0].pose.mocap_latency, None);
    }

    #[test]
    fn latency_from_ticks() {
        let t = FrameTiming {
            camera_mid_exposure: 1000,
            transmit: 4000,
            ..Default::default()
        };
        assert_eq!(t.latency(Some(1_000_000)), Some(Duration::from_millis(3)));
        assert_eq!(t.latency(Some(0)), None);
        assert_eq!(t.latency(None), None);
        // Network values that overflow a Duration: no latency, no panic (issue 10 item 8).
        let huge = FrameTiming {
            camera_mid_exposure: 0,
            transmit: u64::MAX,
            ..Default::default()
        };
        assert_eq!(huge.latency(Some(1)), None);
        assert!(huge.latency(Some(1_000_000)).is_some());
    }
}
