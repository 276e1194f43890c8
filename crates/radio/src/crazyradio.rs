//! The Crazyradio driver: one generic type over a [`UsbBackend`].
//!
//! [`Crazyradio::new`] checks the descriptor, decodes the firmware version, identifies the
//! dongle kind and runs cflib's initialisation sequence (protocol reference §1.4 / §9.1). After
//! that every setting is cached, so a control request (about 1 ms of USB time each,
//! crazyradio-firmware: docs/functional-areas/usb_radio_protocol.md) goes out only when a value
//! changes.
//!
//! ```
//! use std::sync::Arc;
//! use streamline_core::VirtualClock;
//! use streamline_radio::crazyradio::Crazyradio;
//! use streamline_radio::emulated::{Air, EmulatedConfig, EmulatedDongle};
//!
//! let dongle = EmulatedDongle::new(EmulatedConfig::default(), Arc::new(VirtualClock::new()), Air::new());
//! let info = dongle.device_info();
//! let mut radio = Crazyradio::new(dongle, info).unwrap();
//! assert_eq!(radio.version().to_string(), "99.55");
//! radio.set_channel(80).unwrap();
//! // Nobody is on the air: the dongle answers "no ack" after its retries.
//! assert!(!radio.send_packet(&[0xFF]).unwrap().received);
//! ```

use crate::types::{Address, DataRate, MAX_CHANNEL};
use crate::usb::{CRAZYRADIO_PID, CRAZYRADIO_VID, DeviceInfo, EP_IN, EP_OUT, UsbBackend, UsbError};
use std::cmp::Ordering;
use std::fmt;
use std::ops::RangeInclusive;
use std::time::Duration;
use thiserror::Error;

/// Vendor request codes (crazyradio-firmware: firmware/inc/usb.h; crazyradio2-firmware:
/// src/legacy_usb.c).
pub mod request {
    /// SET_RADIO_CHANNEL, wValue = channel.
    pub const SET_RADIO_CHANNEL: u8 = 0x01;
    /// SET_RADIO_ADDRESS, 5-byte data stage, most significant byte first.
    pub const SET_RADIO_ADDRESS: u8 = 0x02;
    /// SET_DATA_RATE, wValue 0 = 250K, 1 = 1M, 2 = 2M.
    pub const SET_DATA_RATE: u8 = 0x03;
    /// SET_RADIO_POWER, wValue 0..=3 (-18, -12, -6, 0 dBm).
    pub const SET_RADIO_POWER: u8 = 0x04;
    /// SET_RADIO_ARD, wValue = delay step or 0x80 | ack payload length.
    pub const SET_RADIO_ARD: u8 = 0x05;
    /// SET_RADIO_ARC, wValue = retries 0..=15.
    pub const SET_RADIO_ARC: u8 = 0x06;
    /// ACK_ENABLE, wValue 0 = no-ack (broadcast), otherwise wait for acks.
    pub const ACK_ENABLE: u8 = 0x10;
    /// SET_CONT_CARRIER, wValue != 0 = unmodulated carrier on.
    pub const SET_CONT_CARRIER: u8 = 0x20;
    /// START_SCAN_CHANNELS (0x40) / GET_SCAN_CHANNELS (0xC0).
    pub const CHANNEL_SCAN: u8 = 0x21;
    /// SET_MODE (PA: 0 legacy, 1 command, 2 PRX).
    pub const SET_MODE: u8 = 0x22;
    /// SET_INLINE_MODE (Crazyradio 2.0 only), wValue 0 off, 1 on, 2 on with RSSI.
    pub const SET_INLINE_MODE: u8 = 0x23;
    /// SET_RADIO_MODE (Crazyradio 2.0 only), wValue 0 PTX, 1 sniffer.
    pub const SET_RADIO_MODE: u8 = 0x24;
    /// SET_PACKET_LOSS_SIMULATION (Crazyradio 2.0 only), data `[loss %, ack loss %]`.
    pub const SET_PACKET_LOSS_SIMULATION: u8 = 0x30;
    /// LAUNCH_BOOTLOADER.
    pub const LAUNCH_BOOTLOADER: u8 = 0xFF;
}

/// Largest radio payload, bytes (nRF24 Enhanced ShockBurst).
pub const MAX_PAYLOAD: usize = 32;
/// Oldest firmware the driver accepts: 0.5 (0x0005 and 0x0050 both read as 0.5).
pub const MIN_VERSION: FirmwareVersion = FirmwareVersion::from_bcd(0x0005);

/// Firmware version as the dongle reports it in bcdDevice.
///
/// cflib prints the two bytes as hex, `"%x.%x"` (cflib: drivers/crazyradio.py), so 0x9955 is
/// "99.55", 0x0053 is "0.53" and the Crazyradio 2.0's 0x0504 is "5.4".
///
/// Ordering follows each dongle's numbering. The PA's minor is a decimal fraction, as cflib's
/// `float("%x.%x")` reads it: 0.5 < 0.51 < 0.53, and 0x0005 and 0x0050 are both 0.5. The
/// Crazyradio 2.0 (majors 5..=98, see [`RadioKind::identify`]) counts minors as integers:
/// 5.4 < 5.10, which a float would get wrong. Equal readings are ordered by raw bcdDevice so
/// the order stays total.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FirmwareVersion {
    bcd: u16,
}

impl FirmwareVersion {
    /// The version for a raw bcdDevice value.
    pub const fn from_bcd(bcd: u16) -> FirmwareVersion {
        FirmwareVersion { bcd }
    }

    /// Raw bcdDevice.
    pub const fn bcd(self) -> u16 {
        self.bcd
    }

    /// Major number: the high byte's hex digits read as decimal (0x99 -> 99).
    pub const fn major(self) -> u8 {
        digits((self.bcd >> 8) as u8)
    }

    /// Minor number: the low byte's hex digits read as decimal (0x55 -> 55, 0x04 -> 4).
    pub const fn minor(self) -> u8 {
        digits((self.bcd & 0xFF) as u8)
    }
}

/// Hex digits of `b` read as a decimal number; nibbles above 9 still give a distinct,
/// monotonic value (0xA5 -> 105), which is all the ordering needs.
const fn digits(b: u8) -> u8 {
    let hi = b >> 4;
    let lo = b & 0x0F;
    if hi == 0 { lo } else { hi * 10 + lo }
}

impl PartialOrd for FirmwareVersion {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl FirmwareVersion {
    fn order_key(self) -> (u8, u16, u16) {
        let minor = u16::from(self.minor());
        let one_digit = self.bcd & 0xFF < 0x10;
        let decimal = !(5..99).contains(&self.major());
        let scaled = if decimal && one_digit {
            minor * 10
        } else {
            minor
        };
        (self.major(), scaled, self.bcd)
    }
}

impl Ord for FirmwareVersion {
    fn cmp(&self, other: &Self) -> Ordering {
        self.order_key().cmp(&other.order_key())
    }
}

impl fmt::Display for FirmwareVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:x}.{:x}", self.bcd >> 8, self.bcd & 0xFF)
    }
}

/// Which dongle answers on 0x1915:0x7777.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RadioKind {
    /// Crazyradio PA (nRF24LU1+), firmware 0.x or the 99.x master builds.
    CrazyradioPa,
    /// Crazyradio 2.0 (nRF52840) in its default PA-compatible USB protocol, firmware 5.x.
    Crazyradio2,
}

impl RadioKind {
    /// Identify the dongle from its firmware version.
    ///
    /// Both dongles share VID/PID in the compatible build and neither host library reads a
    /// product string, so the version is the one reliable tell: the PA's releases are 0.x and
    /// its master builds 99.x (crazyradio-firmware: firmware/src/usbDescriptor.c history),
    /// while the Crazyradio 2.0 encodes its Zephyr VERSION, which starts at 5.0
    /// (crazyradio2-firmware: src/main.c, VERSION). Majors 5..=98 are therefore a 2.0;
    /// anything else is treated as a PA, the more conservative protocol.
    pub fn identify(version: FirmwareVersion) -> RadioKind {
        if (5..99).contains(&version.major()) {
            RadioKind::Crazyradio2
        } else {
            RadioKind::CrazyradioPa
        }
    }
}

impl fmt::Display for RadioKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RadioKind::CrazyradioPa => "Crazyradio PA",
            RadioKind::Crazyradio2 => "Crazyradio 2.0",
        })
    }
}

/// What a dongle's firmware can do, decided once from kind and version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Features {
    /// A no-ack bulk OUT longer than 32 bytes goes out as two equal radio packets
    /// (PA >= 99.55, crazyradio-firmware: firmware/src/main.c `legacyRun`; every Crazyradio
    /// 2.0, crazyradio2-firmware: src/legacy_usb.c).
    pub no_ack_double_packet: bool,
    /// SET_INLINE_MODE 1 (settings in each packet): Crazyradio 2.0 >= 5.1.
    pub inline_mode: bool,
    /// SET_INLINE_MODE 2 (inline mode with an RSSI byte in each answer): Crazyradio 2.0 >= 5.3.
    pub inline_rssi: bool,
    /// The dongle honours SET_RADIO_ARD (the Crazyradio 2.0 accepts and ignores it).
    pub ard: bool,
    /// The dongle transmits at 250 kbit/s (the Crazyradio 2.0 does not).
    pub rate_250k: bool,
    /// Highest channel the dongle transmits on: 125 (PA) or 100 (Crazyradio 2.0).
    pub max_channel: u8,
    /// START/GET_SCAN_CHANNELS exist (firmware >= 0.5). The driver scans in software like
    /// cflib, because of crazyradio-firmware issue #9 (an empty result can read as 64 bytes).
    pub firmware_scan: bool,
}

impl Features {
    /// The features of a dongle of `kind` running `version`.
    pub fn for_dongle(kind: RadioKind, version: FirmwareVersion) -> Features {
        let v = |bcd| version >= FirmwareVersion::from_bcd(bcd);
        match kind {
            RadioKind::CrazyradioPa => Features {
                no_ack_double_packet: v(0x9955),
                inline_mode: false,
                inline_rssi: false,
                ard: true,
                rate_250k: true,
                max_channel: MAX_CHANNEL,
                firmware_scan: v(0x0050),
            },
            RadioKind::Crazyradio2 => Features {
                no_ack_double_packet: true,
                inline_mode: v(0x0501),
                inline_rssi: v(0x0503),
                ard: false,
                rate_250k: false,
                max_channel: 100,
                firmware_scan: true,
            },
        }
    }
}

/// Transmit power, nRF24 scale (the PA amplifies after it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Power {
    /// -18 dBm (wValue 0).
    Minus18Dbm,
    /// -12 dBm (wValue 1).
    Minus12Dbm,
    /// -6 dBm (wValue 2).
    Minus6Dbm,
    /// 0 dBm (wValue 3, firmware default).
    ZeroDbm,
}

impl Power {
    /// wValue of SET_RADIO_POWER.
    pub const fn as_u8(self) -> u8 {
        match self {
            Power::Minus18Dbm => 0,
            Power::Minus12Dbm => 1,
            Power::Minus6Dbm => 2,
            Power::ZeroDbm => 3,
        }
    }

    /// The nRF24 output power, dBm.
    pub const fn dbm(self) -> i8 {
        match self {
            Power::Minus18Dbm => -18,
            Power::Minus12Dbm => -12,
            Power::Minus6Dbm => -6,
            Power::ZeroDbm => 0,
        }
    }
}

/// Auto-retransmit delay: how long the dongle waits for an ack before retrying.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Ard {
    /// A fixed delay, microseconds, 250..=4000 in steps of 250 (wValue `micros / 250 - 1`).
    Delay(u16),
    /// "Long enough for an ack payload of this many bytes", 0..=32 (wValue `0x80 | len`).
    /// The PA re-derives the delay when the data rate changes (crazyradio-firmware:
    /// firmware/src/radio.c `radioUpdateRetr`); cflib's default is 32 bytes (0xA0).
    AckPayloadBytes(u8),
}

impl Ard {
    /// wValue of SET_RADIO_ARD, or the reason the setting is out of range.
    pub fn wire_value(self) -> Result<u16, RadioError> {
        match self {
            Ard::Delay(us) if (250..=4000).contains(&us) && us % 250 == 0 => Ok(us / 250 - 1),
            Ard::Delay(us) => Err(RadioError::BadSetting {
                what: "ARD delay (microseconds)",
                value: i64::from(us),
                allowed: "250..=4000 in steps of 250",
            }),
            Ard::AckPayloadBytes(n) if usize::from(n) <= MAX_PAYLOAD => Ok(0x80 | u16::from(n)),
            Ard::AckPayloadBytes(n) => Err(RadioError::BadSetting {
                what: "ARD ack payload length (bytes)",
                value: i64::from(n),
                allowed: "0..=32",
            }),
        }
    }
}

/// Crazyradio 2.0 inline settings mode (protocol reference §1.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum InlineMode {
    /// Classic PA protocol: settings by control request.
    Off,
    /// Channel, rate, address and ack flag travel in an 8-byte header with each packet.
    On,
    /// As `On`, and each answer carries the ack's RSSI.
    OnWithRssi,
}

impl InlineMode {
    /// wValue of SET_INLINE_MODE.
    pub const fn as_u16(self) -> u16 {
        match self {
            InlineMode::Off => 0,
            InlineMode::On => 1,
            InlineMode::OnWithRssi => 2,
        }
    }
}

/// USB timeouts.
///
/// cflib uses 1000 ms everywhere; crazyflie-link-cpp uses 100 ms writes and 10 ms reads and
/// calls a read timeout "no ack". We keep cflib's 1000 ms for control requests (they are rare
/// and the init sequence is cflib's), but 100 ms for bulk transfers: the dongle answers an
/// ack-enabled packet after at most 16 attempts of at most 4 ms ARD each (about 70 ms), so
/// 100 ms never cuts a legitimate answer short, and a hung dongle is noticed ten times sooner
/// than with cflib. A read timeout is reported as an error, never as "no ack": the dongle
/// always answers an ack-enabled packet, a missing answer means the USB side is broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timeouts {
    /// Vendor control requests (default 1000 ms, as cflib).
    pub control: Duration,
    /// Bulk OUT (default 100 ms).
    pub bulk_write: Duration,
    /// Bulk IN (default 100 ms).
    pub bulk_read: Duration,
    /// Each read while draining stale answers after init (default 1 ms, as crazyradio-rs).
    pub drain_read: Duration,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            control: Duration::from_millis(1000),
            bulk_write: Duration::from_millis(100),
            bulk_read: Duration::from_millis(100),
            drain_read: Duration::from_millis(1),
        }
    }
}

/// Where a packet goes: the three radio settings that select one Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Target {
    /// Radio channel, 0..=125 (2400 + channel MHz).
    pub channel: u8,
    /// Over-the-air data rate.
    pub rate: DataRate,
    /// 5-byte radio address.
    pub address: Address,
}

/// The dongle's answer to one ack-enabled packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ack {
    /// An ack came back within the retries.
    pub received: bool,
    /// Power detector: the ack was stronger than about -64 dBm.
    pub power_detector: bool,
    /// Retransmissions used before the ack, 0..=15 (0 when no ack came).
    pub retries: u8,
    /// RSSI of the ack, dBm (inline mode with RSSI only).
    pub rssi_dbm: Option<i16>,
    /// Ack payload storage; only the first `len` bytes are meaningful.
    pub payload: [u8; MAX_PAYLOAD],
    /// Ack payload length, bytes, 0..=32.
    pub len: u8,
}

impl Ack {
    /// The "no ack" answer.
    pub const NONE: Ack = Ack {
        received: false,
        power_detector: false,
        retries: 0,
        rssi_dbm: None,
        payload: [0; MAX_PAYLOAD],
        len: 0,
    };

    /// The ack payload bytes.
    pub fn payload(&self) -> &[u8] {
        self.payload.get(..usize::from(self.len)).unwrap_or(&[])
    }

    /// Decode a PA-protocol answer: status byte, then the ack payload.
    pub fn decode(answer: &[u8]) -> Result<Ack, RadioError> {
        let (&status, rest) = answer.split_first().ok_or(RadioError::BadAnswer {
            len: 0,
            reason: "empty answer",
        })?;
        Self::from_parts(status, None, rest, answer.len())
    }

    fn from_parts(
        status: u8,
        rssi_dbm: Option<i16>,
        rest: &[u8],
        total: usize,
    ) -> Result<Ack, RadioError> {
        if rest.len() > MAX_PAYLOAD {
            return Err(RadioError::BadAnswer {
                len: total,
                reason: "ack payload longer than 32 bytes",
            });
        }
        let mut payload = [0; MAX_PAYLOAD];
        payload
            .get_mut(..rest.len())
            .ok_or(RadioError::BadAnswer {
                len: total,
                reason: "ack payload longer than 32 bytes",
            })?
            .copy_from_slice(rest);
        let received = status & 0x01 != 0;
        Ok(Ack {
            received,
            power_detector: status & 0x02 != 0,
            retries: status >> 4,
            rssi_dbm: if received { rssi_dbm } else { None },
            payload,
            len: rest.len() as u8,
        })
    }
}

/// Errors from the driver.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RadioError {
    /// A USB transfer failed.
    #[error(transparent)]
    Usb(#[from] UsbError),
    /// The device is not a Crazyradio in its compatible USB protocol.
    #[error(
        "device {vendor_id:04x}:{product_id:04x} is not a Crazyradio (expected 1915:7777; a \
         Crazyradio 2.0 must run its default PA-compatible firmware)"
    )]
    NotACrazyradio {
        /// USB vendor id found.
        vendor_id: u16,
        /// USB product id found.
        product_id: u16,
    },
    /// The firmware predates what this driver supports.
    #[error(
        "Crazyradio firmware {version} is too old (need {minimum} or newer); update it with \
         the Bitcraze client or cfloader"
    )]
    VersionTooOld {
        /// Version found.
        version: FirmwareVersion,
        /// Oldest version accepted.
        minimum: FirmwareVersion,
    },
    /// A setting out of its range; nothing was sent.
    #[error("{what} = {value} is out of range (allowed: {allowed})")]
    BadSetting {
        /// Which setting.
        what: &'static str,
        /// The value asked for.
        value: i64,
        /// The accepted values.
        allowed: &'static str,
    },
    /// The dongle's firmware cannot do this.
    #[error(transparent)]
    Unsupported(Unsupported),
    /// A radio packet carries at most 32 bytes.
    #[error("radio packet of {len} bytes is too long; a packet carries 1 to 32 bytes")]
    PacketTooLong {
        /// Length asked for, bytes.
        len: usize,
    },
    /// A radio packet carries at least one byte.
    #[error("empty radio packet; a packet carries 1 to 32 bytes")]
    EmptyPacket,
    /// The two packets of a double no-ack transfer must have equal lengths.
    #[error(
        "the two packets of a double no-ack transfer have {first} and {second} bytes; the \
         dongle splits the transfer in equal halves, so they must be equal"
    )]
    UnequalHalves {
        /// First packet length, bytes.
        first: usize,
        /// Second packet length, bytes.
        second: usize,
    },
    /// The dongle answered something that is not a valid answer.
    #[error("malformed answer from the dongle ({len} bytes): {reason}")]
    BadAnswer {
        /// Answer length, bytes.
        len: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Packets cannot go out while the continuous carrier test mode is on.
    #[error(
        "the continuous carrier is on: the dongle sends no packets until \
         set_cont_carrier(false)"
    )]
    CarrierOn,
    /// The Crazyradio 2.0 flagged the inline settings of a packet as invalid; it was not sent.
    #[error("the Crazyradio 2.0 rejected the inline settings of the packet (it was not sent)")]
    InlineSettingsRejected,
}

/// A feature the dongle's firmware lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("{kind} firmware {version} does not support {feature}")]
pub struct Unsupported {
    /// The feature asked for.
    pub feature: &'static str,
    /// The dongle kind.
    pub kind: RadioKind,
    /// Its firmware version.
    pub version: FirmwareVersion,
}

/// Settings the driver believes the dongle holds (or, in inline mode, will send with the next
/// packet).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Settings {
    /// Radio channel.
    pub channel: u8,
    /// Data rate.
    pub rate: DataRate,
    /// Radio address.
    pub address: Address,
    /// Transmit power.
    pub power: Power,
    /// Auto-retransmit delay.
    pub ard: Ard,
    /// Auto-retransmit count, 0..=15.
    pub arc: u8,
    /// Wait for acks.
    pub ack_enabled: bool,
    /// Unmodulated carrier on.
    pub cont_carrier: bool,
}

impl Default for Settings {
    /// The values of cflib's init sequence (and the PA's boot values).
    fn default() -> Self {
        Settings {
            channel: 2,
            rate: DataRate::Rate2M,
            address: Address::DEFAULT,
            power: Power::ZeroDbm,
            ard: Ard::AckPayloadBytes(32),
            arc: 3,
            ack_enabled: true,
            cont_carrier: false,
        }
    }
}

/// Which fields of [`Settings`] the dongle is known to hold.
#[derive(Debug, Clone, Copy, Default)]
struct Synced {
    channel: bool,
    rate: bool,
    address: bool,
    power: bool,
    ard: bool,
    arc: bool,
    ack: bool,
    cont_carrier: bool,
}

/// Answer buffer size: one full-speed bulk packet.
const IN_BUF: usize = 64;
/// Inline-mode OUT header, bytes.
const INLINE_HEADER: usize = 8;
/// Stale answers drained at most after init.
const MAX_DRAIN: usize = 16;

/// A Crazyradio PA or 2.0 behind a [`UsbBackend`].
pub struct Crazyradio<B: UsbBackend> {
    backend: B,
    info: DeviceInfo,
    version: FirmwareVersion,
    kind: RadioKind,
    features: Features,
    timeouts: Timeouts,
    settings: Settings,
    synced: Synced,
    inline: InlineMode,
}

impl<B: UsbBackend> fmt::Debug for Crazyradio<B> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Crazyradio")
            .field("kind", &self.kind)
            .field("version", &self.version)
            .field("serial", &self.info.serial)
            .field("settings", &self.settings)
            .field("inline", &self.inline)
            .finish()
    }
}

impl<B: UsbBackend> Crazyradio<B> {
    /// Open the driver on an opened device with the default [`Timeouts`].
    pub fn new(backend: B, info: DeviceInfo) -> Result<Self, RadioError> {
        Self::with_timeouts(backend, info, Timeouts::default())
    }

    /// Open the driver: check VID/PID and version, run cflib's init sequence, drain stale
    /// answers.
    ///
    /// Firmware below 0.5 is refused, as crazyradio-rs does (cflib refuses below 0.3 and skips
    /// SET_CONT_CARRIER and later requests below 0.4): our init sequence sends every request
    /// unconditionally, firmware scanning and the protocol page (crazyradio-firmware:
    /// docs/functional-areas/usb_radio_protocol.md, written for 0.52) start at 0.5, and the
    /// oldest personality the emulated dongle is tested with is 0.53.
    pub fn with_timeouts(
        backend: B,
        info: DeviceInfo,
        timeouts: Timeouts,
    ) -> Result<Self, RadioError> {
        if info.vendor_id != CRAZYRADIO_VID || info.product_id != CRAZYRADIO_PID {
            return Err(RadioError::NotACrazyradio {
                vendor_id: info.vendor_id,
                product_id: info.product_id,
            });
        }
        let version = FirmwareVersion::from_bcd(info.bcd_device);
        if version < MIN_VERSION {
            return Err(RadioError::VersionTooOld {
                version,
                minimum: MIN_VERSION,
            });
        }
        let kind = RadioKind::identify(version);
        let mut radio = Crazyradio {
            backend,
            info,
            version,
            kind,
            features: Features::for_dongle(kind, version),
            timeouts,
            settings: Settings::default(),
            synced: Synced::default(),
            inline: InlineMode::Off,
        };
        radio.init()?;
        Ok(radio)
    }

    /// cflib's sequence (cflib: drivers/crazyradio.py `Crazyradio.__init__`, captured in
    /// protocol reference §9.1): every request is sent, since nothing is known of the dongle.
    /// On a Crazyradio 2.0 the first SET_DATA_RATE also ends any inline mode a previous
    /// program left on.
    fn init(&mut self) -> Result<(), RadioError> {
        let d = Settings::default();
        self.set_data_rate(d.rate)?;
        self.set_channel(d.channel)?;
        self.set_cont_carrier(d.cont_carrier)?;
        self.set_address(d.address)?;
        self.set_power(d.power)?;
        self.set_arc(d.arc)?;
        self.set_ard(d.ard)?;
        self.set_ack_enable(d.ack_enabled)?;
        self.drain();
        Ok(())
    }

    /// Read and drop answers a previous program left in the IN endpoint (crazyradio-rs does
    /// the same with 1 ms reads), so the first real answer is ours.
    fn drain(&mut self) {
        let mut buf = [0u8; IN_BUF];
        for _ in 0..MAX_DRAIN {
            if self
                .backend
                .bulk_in(EP_IN, &mut buf, self.timeouts.drain_read)
                .is_err()
            {
                break;
            }
        }
    }

    /// Firmware version.
    pub fn version(&self) -> FirmwareVersion {
        self.version
    }

    /// Dongle kind.
    pub fn kind(&self) -> RadioKind {
        self.kind
    }

    /// Version-gated features.
    pub fn features(&self) -> Features {
        self.features
    }

    /// Descriptor facts of the opened device.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Current settings.
    pub fn settings(&self) -> Settings {
        self.settings
    }

    /// Current inline mode.
    pub fn inline_mode(&self) -> InlineMode {
        self.inline
    }

    /// Timeouts in use.
    pub fn timeouts(&self) -> Timeouts {
        self.timeouts
    }

    /// Change the timeouts.
    pub fn set_timeouts(&mut self, timeouts: Timeouts) {
        self.timeouts = timeouts;
    }

    /// The backend (e.g. to inspect an emulated dongle).
    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// The backend, mutably. Transfers made through it bypass the settings cache.
    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// Give the backend back.
    pub fn into_backend(self) -> B {
        self.backend
    }

    fn unsupported(&self, feature: &'static str) -> RadioError {
        RadioError::Unsupported(Unsupported {
            feature,
            kind: self.kind,
            version: self.version,
        })
    }

    fn control(&mut self, req: u8, value: u16, data: &[u8]) -> Result<(), RadioError> {
        self.backend
            .control_out(req, value, 0, data, self.timeouts.control)?;
        Ok(())
    }

    /// Send a setting's control request; the cache flag is set only when it went through.
    fn push(
        &mut self,
        req: u8,
        value: u16,
        data: &[u8],
        flag: fn(&mut Synced) -> &mut bool,
    ) -> Result<(), RadioError> {
        *flag(&mut self.synced) = false;
        self.control(req, value, data)?;
        *flag(&mut self.synced) = true;
        Ok(())
    }

    /// Settings that inline packets carry are only recorded while inline mode is on: the next
    /// packet applies them, and no control request (which would end inline mode on the
    /// Crazyradio 2.0) goes out.
    fn inline_on(&self) -> bool {
        self.inline != InlineMode::Off
    }

    /// Set the radio channel, 0..=125 (0..=100 on a Crazyradio 2.0, which does not transmit
    /// above 100).
    pub fn set_channel(&mut self, channel: u8) -> Result<(), RadioError> {
        if channel > self.features.max_channel {
            return Err(RadioError::BadSetting {
                what: "radio channel",
                value: i64::from(channel),
                allowed: if self.kind == RadioKind::Crazyradio2 {
                    "0..=100 on a Crazyradio 2.0"
                } else {
                    "0..=125"
                },
            });
        }
        if self.synced.channel && self.settings.channel == channel {
            return Ok(());
        }
        self.settings.channel = channel;
        if self.inline_on() {
            self.synced.channel = false;
            return Ok(());
        }
        self.push(request::SET_RADIO_CHANNEL, u16::from(channel), &[], |s| {
            &mut s.channel
        })
    }

    /// Set the data rate (the Crazyradio 2.0 does not transmit at 250K).
    pub fn set_data_rate(&mut self, rate: DataRate) -> Result<(), RadioError> {
        if rate == DataRate::Rate250K && !self.features.rate_250k {
            return Err(self.unsupported("the 250K data rate"));
        }
        if self.synced.rate && self.settings.rate == rate {
            return Ok(());
        }
        self.settings.rate = rate;
        if self.inline_on() {
            self.synced.rate = false;
            return Ok(());
        }
        self.push(request::SET_DATA_RATE, u16::from(rate.as_u8()), &[], |s| {
            &mut s.rate
        })
    }

    /// Set the 5-byte radio address.
    pub fn set_address(&mut self, address: Address) -> Result<(), RadioError> {
        if self.synced.address && self.settings.address == address {
            return Ok(());
        }
        self.settings.address = address;
        if self.inline_on() {
            self.synced.address = false;
            return Ok(());
        }
        self.push(request::SET_RADIO_ADDRESS, 0, &address.0, |s| {
            &mut s.address
        })
    }

    /// Set the transmit power.
    pub fn set_power(&mut self, power: Power) -> Result<(), RadioError> {
        if self.synced.power && self.settings.power == power {
            return Ok(());
        }
        self.settings.power = power;
        self.push(
            request::SET_RADIO_POWER,
            u16::from(power.as_u8()),
            &[],
            |s| &mut s.power,
        )
    }

    /// Set the auto-retransmit delay (sent to a Crazyradio 2.0 too, which ignores it).
    pub fn set_ard(&mut self, ard: Ard) -> Result<(), RadioError> {
        let value = ard.wire_value()?;
        if self.synced.ard && self.settings.ard == ard {
            return Ok(());
        }
        self.settings.ard = ard;
        self.push(request::SET_RADIO_ARD, value, &[], |s| &mut s.ard)
    }

    /// Set the auto-retransmit count, 0..=15.
    pub fn set_arc(&mut self, arc: u8) -> Result<(), RadioError> {
        if arc > 15 {
            return Err(RadioError::BadSetting {
                what: "ARC (retransmissions)",
                value: i64::from(arc),
                allowed: "0..=15",
            });
        }
        if self.synced.arc && self.settings.arc == arc {
            return Ok(());
        }
        self.settings.arc = arc;
        self.push(request::SET_RADIO_ARC, u16::from(arc), &[], |s| &mut s.arc)
    }

    /// Wait for acks (true) or send fire-and-forget (false).
    pub fn set_ack_enable(&mut self, enabled: bool) -> Result<(), RadioError> {
        if self.synced.ack && self.settings.ack_enabled == enabled {
            return Ok(());
        }
        self.settings.ack_enabled = enabled;
        if self.inline_on() {
            self.synced.ack = false;
            return Ok(());
        }
        self.push(request::ACK_ENABLE, u16::from(enabled), &[], |s| &mut s.ack)
    }

    /// Unmodulated carrier on or off (a test mode; the PA ignores packets while it is on).
    pub fn set_cont_carrier(&mut self, on: bool) -> Result<(), RadioError> {
        if self.synced.cont_carrier && self.settings.cont_carrier == on {
            return Ok(());
        }
        self.settings.cont_carrier = on;
        self.push(request::SET_CONT_CARRIER, u16::from(on), &[], |s| {
            &mut s.cont_carrier
        })
    }

    /// Turn Crazyradio 2.0 inline settings mode on or off. A stall (older firmware) is
    /// reported as [`RadioError::Unsupported`].
    pub fn set_inline_mode(&mut self, mode: InlineMode) -> Result<(), RadioError> {
        if mode == self.inline {
            return Ok(());
        }
        let feature_ok = match mode {
            InlineMode::Off => true,
            InlineMode::On => self.features.inline_mode,
            InlineMode::OnWithRssi => self.features.inline_rssi,
        };
        let feature = if mode == InlineMode::OnWithRssi {
            "inline mode with RSSI"
        } else {
            "inline mode"
        };
        if !feature_ok {
            return Err(self.unsupported(feature));
        }
        match self.control(request::SET_INLINE_MODE, mode.as_u16(), &[]) {
            Ok(()) => {
                self.inline = mode;
                if mode == InlineMode::Off {
                    self.resync()?;
                }
                Ok(())
            }
            Err(RadioError::Usb(UsbError::Stall)) => Err(self.unsupported(feature)),
            Err(e) => Err(e),
        }
    }

    /// After inline mode ends, push the carried settings changed since the last packet, so
    /// the next classic packet goes where the settings say.
    fn resync(&mut self) -> Result<(), RadioError> {
        let s = self.settings;
        if !self.synced.rate {
            self.push(
                request::SET_DATA_RATE,
                u16::from(s.rate.as_u8()),
                &[],
                |s| &mut s.rate,
            )?;
        }
        if !self.synced.channel {
            self.push(request::SET_RADIO_CHANNEL, u16::from(s.channel), &[], |s| {
                &mut s.channel
            })?;
        }
        if !self.synced.address {
            self.push(request::SET_RADIO_ADDRESS, 0, &s.address.0, |s| {
                &mut s.address
            })?;
        }
        if !self.synced.ack {
            self.push(request::ACK_ENABLE, u16::from(s.ack_enabled), &[], |s| {
                &mut s.ack
            })?;
        }
        Ok(())
    }

    fn check_carrier(&self) -> Result<(), RadioError> {
        if self.settings.cont_carrier {
            Err(RadioError::CarrierOn)
        } else {
            Ok(())
        }
    }

    fn check_len(data: &[u8]) -> Result<(), RadioError> {
        if data.is_empty() {
            Err(RadioError::EmptyPacket)
        } else if data.len() > MAX_PAYLOAD {
            Err(RadioError::PacketTooLong { len: data.len() })
        } else {
            Ok(())
        }
    }

    /// Send one packet with the current settings and wait for its ack.
    ///
    /// Bulk OUT on 0x01, one bulk IN on 0x81 into a 64-byte buffer. No heap allocation.
    pub fn send_packet(&mut self, data: &[u8]) -> Result<Ack, RadioError> {
        Self::check_len(data)?;
        self.check_carrier()?;
        self.set_ack_enable(true)?;
        if self.inline_on() {
            return self.send_inline(data);
        }
        self.backend
            .bulk_out(EP_OUT, data, self.timeouts.bulk_write)?;
        let mut buf = [0u8; IN_BUF];
        let n = self
            .backend
            .bulk_in(EP_IN, &mut buf, self.timeouts.bulk_read)?;
        let answer = buf.get(..n).ok_or(RadioError::BadAnswer {
            len: n,
            reason: "backend reported more bytes than the buffer holds",
        })?;
        Ack::decode(answer)
    }

    /// Send one packet without waiting for an ack (ACK_ENABLE 0 first if needed). No IN
    /// transfer is read: the PA produces none.
    pub fn send_packet_no_ack(&mut self, data: &[u8]) -> Result<(), RadioError> {
        Self::check_len(data)?;
        self.check_carrier()?;
        self.set_ack_enable(false)?;
        if self.inline_on() {
            return self.send_inline(data).map(|_| ());
        }
        self.backend
            .bulk_out(EP_OUT, data, self.timeouts.bulk_write)?;
        Ok(())
    }

    /// Send two no-ack packets of equal length.
    ///
    /// Longer than 16 bytes each, they go in one bulk transfer that the firmware splits in
    /// halves (PA >= 99.55, Crazyradio 2.0). Up to 16 bytes each the firmware would send the
    /// 2n-byte transfer as ONE packet, and 2 x 32 bytes would stall a Crazyradio 2.0 until
    /// the next transfer, so those go as two transfers instead.
    pub fn send_two_no_ack(&mut self, a: &[u8], b: &[u8]) -> Result<(), RadioError> {
        Self::check_len(a)?;
        Self::check_len(b)?;
        if a.len() != b.len() {
            return Err(RadioError::UnequalHalves {
                first: a.len(),
                second: b.len(),
            });
        }
        self.check_carrier()?;
        if !self.features.no_ack_double_packet {
            return Err(self.unsupported("two no-ack packets per USB transfer"));
        }
        if self.inline_on() {
            return Err(self.unsupported("two no-ack packets per transfer in inline mode"));
        }
        self.set_ack_enable(false)?;
        // Up to 16 bytes each the firmware would see one packet. On a Crazyradio 2.0 a
        // 64-byte transfer (2 x 32) reads as "more follows" and waits for the next transfer
        // (crazyradio2-firmware: src/legacy_usb.c `crazyradio_out_cb`).
        let as_two = a.len() * 2 <= MAX_PAYLOAD
            || (self.kind == RadioKind::Crazyradio2 && a.len() == MAX_PAYLOAD);
        if as_two {
            self.backend.bulk_out(EP_OUT, a, self.timeouts.bulk_write)?;
            self.backend.bulk_out(EP_OUT, b, self.timeouts.bulk_write)?;
            return Ok(());
        }
        let mut buf = [0u8; 2 * MAX_PAYLOAD];
        let both = buf
            .get_mut(..2 * a.len())
            .ok_or(RadioError::PacketTooLong {
                len: a.len() + b.len(),
            })?;
        let (first, second) = both.split_at_mut(a.len());
        first.copy_from_slice(a);
        second.copy_from_slice(b);
        self.backend
            .bulk_out(EP_OUT, both, self.timeouts.bulk_write)?;
        Ok(())
    }

    /// Send one packet to the broadcast address FFE7E7E7E7 on the current channel and rate:
    /// address set (if needed), ack off, no IN read. The address stays set afterwards.
    pub fn broadcast(&mut self, data: &[u8]) -> Result<(), RadioError> {
        Self::check_len(data)?;
        self.set_address(Address::BROADCAST)?;
        self.send_packet_no_ack(data)
    }

    /// Two equal-length packets to the broadcast address in one transfer where the firmware
    /// allows it (see [`Self::send_two_no_ack`]); e.g. two packed-localization packets.
    pub fn broadcast_two(&mut self, a: &[u8], b: &[u8]) -> Result<(), RadioError> {
        Self::check_len(a)?;
        Self::check_len(b)?;
        self.set_address(Address::BROADCAST)?;
        self.send_two_no_ack(a, b)
    }

    /// Apply `target` (only the settings that differ) and send one packet with ack. With
    /// inline mode on, the settings ride in the packet's header instead.
    pub fn send_to(&mut self, target: &Target, data: &[u8]) -> Result<Ack, RadioError> {
        Self::check_len(data)?;
        self.set_data_rate(target.rate)?;
        self.set_channel(target.channel)?;
        self.set_address(target.address)?;
        self.send_packet(data)
    }

    /// Scan `channels` in software as cflib does (cflib: drivers/crazyradio.py
    /// `scan_channels`, used with the packet `FF` by crtp/radiodriver.py): set rate and
    /// address, then per channel set the channel and send `packet` with ack; the channels that
    /// acked are returned. Unlike the PA's firmware scan, 2M scans every channel, as cflib.
    /// cflib's `scan_interface` sets ARC 1 first to go faster; call [`Self::set_arc`] for that.
    /// Channels above the dongle's highest (100 on a Crazyradio 2.0) can never ack and are
    /// skipped.
    pub fn scan_channels(
        &mut self,
        rate: DataRate,
        address: Address,
        channels: RangeInclusive<u8>,
        packet: &[u8],
    ) -> Result<Vec<u8>, RadioError> {
        Self::check_len(packet)?;
        self.set_data_rate(rate)?;
        self.set_address(address)?;
        let mut found = Vec::new();
        let max = self.features.max_channel;
        for ch in channels.filter(|&c| c <= max) {
            self.set_channel(ch)?;
            if self.send_packet(packet)?.received {
                found.push(ch);
            }
        }
        Ok(found)
    }

    /// One inline-mode exchange: OUT `[len][rate | ack << 4][channel][address][payload]`,
    /// IN `[len][flags][rssi (mode 2)][ack payload]` (protocol reference §1.5,
    /// crazyradio2-firmware: src/legacy_usb.c). The IN always comes.
    fn send_inline(&mut self, data: &[u8]) -> Result<Ack, RadioError> {
        let s = self.settings;
        let total = INLINE_HEADER + data.len();
        let mut out = [0u8; INLINE_HEADER + MAX_PAYLOAD];
        let header = [
            total as u8,
            s.rate.as_u8() | (u8::from(s.ack_enabled) << 4),
            s.channel,
        ];
        let (head, rest) = out.split_at_mut(3);
        head.copy_from_slice(&header);
        let (addr, payload) = rest.split_at_mut(5);
        addr.copy_from_slice(&s.address.0);
        payload
            .get_mut(..data.len())
            .ok_or(RadioError::PacketTooLong { len: data.len() })?
            .copy_from_slice(data);
        let packet = out
            .get(..total)
            .ok_or(RadioError::PacketTooLong { len: data.len() })?;
        self.synced.channel = false;
        self.synced.rate = false;
        self.synced.address = false;
        self.synced.ack = false;
        self.backend
            .bulk_out(EP_OUT, packet, self.timeouts.bulk_write)?;
        let mut buf = [0u8; IN_BUF];
        let n = self
            .backend
            .bulk_in(EP_IN, &mut buf, self.timeouts.bulk_read)?;
        let answer = buf.get(..n).ok_or(RadioError::BadAnswer {
            len: n,
            reason: "backend reported more bytes than the buffer holds",
        })?;
        let ack = decode_inline(answer, self.inline == InlineMode::OnWithRssi)?;
        // The firmware keeps inline settings as if set by control request.
        self.synced.channel = true;
        self.synced.rate = true;
        self.synced.address = true;
        self.synced.ack = true;
        Ok(ack)
    }
}

/// Decode an inline-mode answer `[len][flags][rssi?][payload]`.
fn decode_inline(answer: &[u8], with_rssi: bool) -> Result<Ack, RadioError> {
    let n = answer.len();
    let bad = |reason| RadioError::BadAnswer { len: n, reason };
    let (&len, rest) = answer.split_first().ok_or(bad("empty answer"))?;
    if usize::from(len) != n {
        return Err(bad("inline length byte does not match the transfer"));
    }
    let (&flags, rest) = rest
        .split_first()
        .ok_or(bad("inline answer without flags"))?;
    if flags & 0x04 != 0 {
        return Err(RadioError::InlineSettingsRejected);
    }
    let (rssi, rest) = if with_rssi {
        let (&r, rest) = rest
            .split_first()
            .ok_or(bad("inline answer without RSSI"))?;
        (Some(-i16::from(r)), rest)
    } else {
        (None, rest)
    };
    Ack::from_parts(flags & 0xF3, rssi, rest, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_decoding_follows_cflib() {
        let v = FirmwareVersion::from_bcd(0x9955);
        assert_eq!(v.to_string(), "99.55");
        assert_eq!((v.major(), v.minor()), (99, 55));
        assert_eq!(FirmwareVersion::from_bcd(0x0053).to_string(), "0.53");
        assert_eq!(FirmwareVersion::from_bcd(0x0504).to_string(), "5.4");
        assert!(FirmwareVersion::from_bcd(0x0510) > FirmwareVersion::from_bcd(0x0504));
        assert!(FirmwareVersion::from_bcd(0x0053) > FirmwareVersion::from_bcd(0x0050));
        assert!(FirmwareVersion::from_bcd(0x0040) < MIN_VERSION);
        assert!(FirmwareVersion::from_bcd(0x0004) < MIN_VERSION);
        // PA minors are decimal fractions: "0.5" == "0.50" < "0.51"; "0.6" > "0.53".
        assert!(FirmwareVersion::from_bcd(0x0050) >= MIN_VERSION);
        assert!(FirmwareVersion::from_bcd(0x0005) < FirmwareVersion::from_bcd(0x0051));
        assert!(FirmwareVersion::from_bcd(0x0006) > FirmwareVersion::from_bcd(0x0053));
        assert!(FirmwareVersion::from_bcd(0x9955) > FirmwareVersion::from_bcd(0x9950));
        // Crazyradio 2.0 minors are integers: 5.10 > 5.4 > 5.1.
        assert!(FirmwareVersion::from_bcd(0x0504) > FirmwareVersion::from_bcd(0x0501));
        assert!(FirmwareVersion::from_bcd(0x9955) > FirmwareVersion::from_bcd(0x0504));
    }

    #[test]
    fn kind_and_features_by_version() {
        let pa = FirmwareVersion::from_bcd(0x9955);
        let old_pa = FirmwareVersion::from_bcd(0x0053);
        let cr2 = FirmwareVersion::from_bcd(0x0504);
        assert_eq!(RadioKind::identify(pa), RadioKind::CrazyradioPa);
        assert_eq!(RadioKind::identify(old_pa), RadioKind::CrazyradioPa);
        assert_eq!(RadioKind::identify(cr2), RadioKind::Crazyradio2);
        let f = Features::for_dongle(RadioKind::CrazyradioPa, pa);
        assert!(f.no_ack_double_packet && !f.inline_mode && f.rate_250k && f.ard);
        let f = Features::for_dongle(RadioKind::CrazyradioPa, old_pa);
        assert!(!f.no_ack_double_packet);
        let f = Features::for_dongle(RadioKind::Crazyradio2, cr2);
        assert!(f.no_ack_double_packet && f.inline_mode && f.inline_rssi && !f.rate_250k);
        assert_eq!(f.max_channel, 100);
        let f = Features::for_dongle(RadioKind::Crazyradio2, FirmwareVersion::from_bcd(0x0502));
        assert!(f.inline_mode && !f.inline_rssi);
        let f = Features::for_dongle(RadioKind::Crazyradio2, FirmwareVersion::from_bcd(0x0500));
        assert!(!f.inline_mode);
    }

    #[test]
    fn ard_wire_values() {
        assert_eq!(Ard::Delay(250).wire_value().unwrap(), 0);
        assert_eq!(Ard::Delay(4000).wire_value().unwrap(), 15);
        assert_eq!(Ard::AckPayloadBytes(32).wire_value().unwrap(), 0xA0);
        assert_eq!(Ard::AckPayloadBytes(0).wire_value().unwrap(), 0x80);
        assert!(Ard::Delay(0).wire_value().is_err());
        assert!(Ard::Delay(300).wire_value().is_err());
        assert!(Ard::Delay(4250).wire_value().is_err());
        assert!(Ard::AckPayloadBytes(33).wire_value().is_err());
    }

    #[test]
    fn ack_decoding_matches_cflib_vector() {
        // Protocol reference §9.1: IN `21 F7` -> ack, no power detector, retry 2, data f7.
        let a = Ack::decode(&[0x21, 0xF7]).unwrap();
        assert!(a.received);
        assert!(!a.power_detector);
        assert_eq!(a.retries, 2);
        assert_eq!(a.payload(), &[0xF7]);
        let none = Ack::decode(&[0x00]).unwrap();
        assert_eq!(none, Ack::NONE);
        assert!(Ack::decode(&[]).is_err());
        assert!(Ack::decode(&[1; 34]).is_err());
        let pd = Ack::decode(&[0xF3]).unwrap();
        assert!(pd.received && pd.power_detector);
        assert_eq!(pd.retries, 15);
    }

    #[test]
    fn inline_answer_decoding() {
        let a = decode_inline(&[5, 0x11, 40, 0xF3, 0x01], true).unwrap();
        assert!(a.received);
        assert_eq!(a.retries, 1);
        assert_eq!(a.rssi_dbm, Some(-40));
        assert_eq!(a.payload(), &[0xF3, 0x01]);
        let a = decode_inline(&[3, 0x01, 0xF3], false).unwrap();
        assert_eq!(a.payload(), &[0xF3]);
        assert_eq!(a.rssi_dbm, None);
        assert_eq!(
            decode_inline(&[2, 0x04], false),
            Err(RadioError::InlineSettingsRejected)
        );
        assert!(decode_inline(&[3, 0x01], false).is_err());
        assert!(decode_inline(&[], false).is_err());
        assert!(decode_inline(&[1], false).is_err());
        assert!(decode_inline(&[2, 0x01], true).is_err());
        // No ack: no RSSI reported even if a byte is there.
        assert_eq!(decode_inline(&[3, 0x00, 0], true).unwrap().rssi_dbm, None);
    }

    /// A dongle that answers every packet with `[0x01, 0xF3]` and can be told to fail.
    #[derive(Default)]
    struct Fake {
        fail_control: bool,
        controls: usize,
    }

    impl UsbBackend for Fake {
        fn control_out(
            &mut self,
            _r: u8,
            _v: u16,
            _i: u16,
            _d: &[u8],
            _t: Duration,
        ) -> Result<usize, UsbError> {
            self.controls += 1;
            if self.fail_control {
                Err(UsbError::Timeout)
            } else {
                Ok(0)
            }
        }
        fn control_in(
            &mut self,
            _r: u8,
            _v: u16,
            _i: u16,
            _b: &mut [u8],
            _t: Duration,
        ) -> Result<usize, UsbError> {
            Ok(0)
        }
        fn bulk_out(&mut self, _e: u8, d: &[u8], _t: Duration) -> Result<usize, UsbError> {
            Ok(d.len())
        }
        fn bulk_in(&mut self, _e: u8, b: &mut [u8], t: Duration) -> Result<usize, UsbError> {
            if t == Timeouts::default().drain_read {
                return Err(UsbError::Timeout);
            }
            b[..2].copy_from_slice(&[0x01, 0xF3]);
            Ok(2)
        }
    }

    fn info() -> DeviceInfo {
        DeviceInfo {
            vendor_id: CRAZYRADIO_VID,
            product_id: CRAZYRADIO_PID,
            bcd_device: 0x9955,
            serial: None,
            location: "fake".into(),
        }
    }

    #[test]
    fn a_failed_request_is_retried_next_time() {
        let mut r = Crazyradio::new(Fake::default(), info()).unwrap();
        assert_eq!(r.backend().controls, 8);
        r.backend_mut().fail_control = true;
        assert!(r.set_channel(40).is_err());
        r.backend_mut().fail_control = false;
        r.set_channel(40).unwrap();
        assert_eq!(r.backend().controls, 10, "not cached after the failure");
        r.set_channel(40).unwrap();
        assert_eq!(r.backend().controls, 10);
    }

    #[test]
    fn send_packet_is_cheap() {
        // The driver's own cost per packet (no allocation, a few copies): well under 5 us
        // even in a debug build on a loaded machine.
        let mut r = Crazyradio::new(Fake::default(), info()).unwrap();
        let n = 20_000u32;
        let t0 = std::time::Instant::now();
        for _ in 0..n {
            let a = r.send_packet(&[0xFF]).unwrap();
            assert!(a.received);
        }
        let per = t0.elapsed() / n;
        assert!(per < Duration::from_micros(5), "{per:?} per packet");
    }

    proptest::proptest! {
        #[test]
        fn version_order_is_total(a: u16, b: u16) {
            let (va, vb) = (FirmwareVersion::from_bcd(a), FirmwareVersion::from_bcd(b));
            proptest::prop_assert_eq!(va.cmp(&vb) == Ordering::Equal, a == b);
            proptest::prop_assert_eq!(va.cmp(&vb), vb.cmp(&va).reverse());
        }

        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..70), rssi: bool) {
            let _ = Ack::decode(&bytes);
            let _ = decode_inline(&bytes, rssi);
        }
    }
}
