//! `streamline-radio`: the Crazyradio driver and the links built on it.
//!
//! The driver is generic over [`UsbBackend`]: the real dongle through `rusb`, or the emulated
//! dongle that answers every request as the PA firmware does and carries packets to simulated
//! peers. A radio thread per dongle runs the blocking USB calls behind bounded channels.

pub mod usb;

pub use usb::{DeviceInfo, UsbBackend, UsbError};
pub mod types;

pub use types::{Address, DataRate, MAX_CHANNEL};
pub mod crazyradio;
pub mod emulated;
pub mod rusb_backend;

pub use crazyradio::{
    Ack, Ard, Crazyradio, Features, FirmwareVersion, InlineMode, Power, RadioError, RadioKind,
    Settings, Target, Timeouts,
};
pub use emulated::{
    AckReply, Air, EchoPeer, EmulatedConfig, EmulatedDongle, Peer, Personality, SharedPeer, Timing,
};
pub use rusb_backend::{DongleInfo, RusbBackend, list_dongles, open_by_index, open_by_serial};
