//! `streamline-radio`: the Crazyradio driver and the links built on it.
//!
//! The driver is generic over [`UsbBackend`]: the real dongle through `rusb`, or the emulated
//! dongle that answers every request as the PA firmware does and carries packets to simulated
//! peers. A radio thread per dongle runs the blocking USB calls behind bounded channels.

pub mod usb;

pub use usb::{DeviceInfo, UsbBackend, UsbError};
pub mod types;

pub use types::{Address, DataRate, MAX_CHANNEL};
pub mod uri;

pub use uri::{CRAZYSIM_BASE_PORT, Dongle, LinkUri, RadioUri, UdpUri, UriError, UriErrorKind};
pub mod clock;

pub use clock::MonotonicClock;
pub mod udp;

pub use udp::{UdpError, UdpLink, UdpStats};
