//! `streamline-radio`: the Crazyradio driver and the links built on it.
//!
//! The driver, [`Crazyradio`], is generic over [`UsbBackend`]: the real dongle through `rusb`
//! ([`RusbBackend`]), or the [`EmulatedDongle`] that answers every request as the dongle
//! firmware does and carries packets "over the air" to simulated [`Peer`]s. A
//! [`RadioScheduler`] decides what goes on the air each radio tick (broadcasts, one
//! latest-wins setpoint per Crazyflie, then background traffic), and [`RadioThread`] runs it on
//! its own OS thread per dongle behind bounded channels, so the control loop never waits on
//! USB. [`UdpLink`] carries CRTP over UDP to simulators ([`UdpThread`] serves such links with
//! a radio thread's interface and events), [`LinkUri`] parses `radio://` and
//! `udp://` URIs, and [`MonotonicClock`] is the real-time [`streamline_core::Clock`].
//!
//! ```
//! use std::sync::Arc;
//! use streamline_core::VirtualClock;
//! use streamline_radio::{Address, Air, Crazyradio, DataRate, EchoPeer, EmulatedConfig,
//!     EmulatedDongle, Target};
//!
//! let air = Air::new();
//! let target = Target { channel: 80, rate: DataRate::Rate2M, address: Address::DEFAULT };
//! air.add_peer(target, EchoPeer::shared().1);
//! let dongle = EmulatedDongle::new(EmulatedConfig::default(), Arc::new(VirtualClock::new()), air);
//! let info = dongle.device_info();
//! let mut radio = Crazyradio::new(dongle, info).unwrap();
//! let ack = radio.send_to(&target, &[0xFF]).unwrap();
//! assert!(ack.received);
//! ```

#![deny(missing_docs)]

pub mod clock;
pub mod crazyradio;
pub mod emulated;
pub mod rusb_backend;
pub mod scheduler;
pub mod thread;
pub mod udp;
pub mod udp_thread;
pub mod usb;

// The URI grammar and the plain radio types live in `streamline-crtp`, so that configuration
// validation can parse URIs without depending on this crate's USB stack; re-exported under
// their old paths so `streamline_radio::uri` and `streamline_radio::types` keep working.
pub use streamline_crtp::radio_types as types;
pub use streamline_crtp::uri;

pub use clock::MonotonicClock;
pub use crazyradio::{
    Ack, Ard, Crazyradio, Features, FirmwareVersion, InlineMode, Power, RadioError, RadioKind,
    Settings, Target, Timeouts,
};
pub use emulated::{
    AckReply, Air, EchoPeer, EmulatedConfig, EmulatedDongle, Peer, Personality, SharedPeer, Timing,
};
pub use rusb_backend::{DongleInfo, RusbBackend, list_dongles, open_by_index, open_by_serial};
pub use scheduler::{
    CaptureSink, ChannelCapture, DongleCounters, LinkId, RadioEvent, RadioScheduler,
    SchedulerConfig,
};
pub use thread::{
    RadioThread, RadioThreadError, SHUTDOWN_FLUSH, SHUTDOWN_WAIT, ShutdownReport, ThreadEvent,
};
pub use types::{Address, DataRate, MAX_CHANNEL};
pub use udp::{UdpError, UdpLink, UdpStats};
pub use udp_thread::{UdpThread, UdpThreadError};
pub use uri::{CRAZYSIM_BASE_PORT, Dongle, LinkUri, RadioUri, UdpUri, UriError, UriErrorKind};
pub use usb::{DeviceInfo, UsbBackend, UsbError};
