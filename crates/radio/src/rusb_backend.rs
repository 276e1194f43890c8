//! The real dongle through `rusb` (libusb, vendored).
//!
//! Always through an explicit [`rusb::Context`]: rusb's global context panics with "Can't
//! init Global usb context" where libusb cannot start (containers without usbfs), while
//! `Context::new()` returns an error we report as [`UsbError::Unavailable`].
//!
//! Opening follows cflib (cflib: drivers/crazyradio.py): set configuration 1, on Linux a USB
//! reset, then (as crazyradio-rs: src/lib.rs) claim interface 0.

use crate::crazyradio::{FirmwareVersion, RadioKind};
use crate::usb::{CRAZYRADIO_PID, CRAZYRADIO_VID, DeviceInfo, UsbBackend, UsbError};
use rusb::UsbContext;
use std::time::Duration;

/// bmRequestType of a vendor request to the device, host to device.
const REQ_OUT: u8 = 0x40;
/// bmRequestType of a vendor request to the device, device to host.
const REQ_IN: u8 = 0xC0;
/// Timeout for descriptor reads while listing.
const DESCRIPTOR_TIMEOUT: Duration = Duration::from_millis(1000);

/// Map a libusb error to ours.
pub fn map_error(e: rusb::Error) -> UsbError {
    match e {
        rusb::Error::Timeout => UsbError::Timeout,
        rusb::Error::Pipe => UsbError::Stall,
        rusb::Error::NoDevice => UsbError::NoDevice,
        rusb::Error::Access => UsbError::Access,
        rusb::Error::Busy => UsbError::Other(
            "the Crazyradio is in use by another program (libusb: resource busy)".into(),
        ),
        other => UsbError::Other(other.to_string()),
    }
}

fn context() -> Result<rusb::Context, UsbError> {
    rusb::Context::new().map_err(|e| UsbError::Unavailable(e.to_string()))
}

/// bcdDevice back from rusb's decoded [`rusb::Version`] (it splits the BCD nibbles; for
/// well-formed BCD, which every Crazyradio reports, this is exact).
fn bcd_of(v: rusb::Version) -> u16 {
    let major = u16::from(v.major());
    ((major / 10) << 12)
        | ((major % 10) << 8)
        | (u16::from(v.minor()) << 4)
        | u16::from(v.sub_minor())
}

/// A Crazyradio found on the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DongleInfo {
    /// Serial number (chip id), if it could be read.
    pub serial: Option<String>,
    /// Raw bcdDevice.
    pub bcd_device: u16,
    /// Firmware version decoded from bcdDevice.
    pub version: FirmwareVersion,
    /// Dongle kind guessed from the version.
    pub kind: RadioKind,
    /// USB bus number.
    pub bus: u8,
    /// USB device address on the bus.
    pub address: u8,
    /// Why the serial could not be read (typically [`UsbError::Access`]: missing udev rule).
    pub access_problem: Option<UsbError>,
}

fn crazyradios(ctx: &rusb::Context) -> Result<Vec<rusb::Device<rusb::Context>>, UsbError> {
    let list = ctx.devices().map_err(map_error)?;
    Ok(list
        .iter()
        .filter(|d| {
            d.device_descriptor()
                .map(|desc| {
                    desc.vendor_id() == CRAZYRADIO_VID && desc.product_id() == CRAZYRADIO_PID
                })
                .unwrap_or(false)
        })
        .collect())
}

fn read_serial(device: &rusb::Device<rusb::Context>) -> Result<Option<String>, UsbError> {
    let desc = device.device_descriptor().map_err(map_error)?;
    if desc.serial_number_string_index().is_none() {
        return Ok(None);
    }
    let handle = device.open().map_err(map_error)?;
    let langs = handle
        .read_languages(DESCRIPTOR_TIMEOUT)
        .map_err(map_error)?;
    match langs.first() {
        Some(&lang) => handle
            .read_serial_number_string(lang, &desc, DESCRIPTOR_TIMEOUT)
            .map(Some)
            .map_err(map_error),
        None => Ok(None),
    }
}

fn describe(device: &rusb::Device<rusb::Context>) -> Result<DongleInfo, UsbError> {
    let desc = device.device_descriptor().map_err(map_error)?;
    let bcd = bcd_of(desc.device_version());
    let version = FirmwareVersion::from_bcd(bcd);
    let (serial, access_problem) = match read_serial(device) {
        Ok(s) => (s, None),
        Err(e) => (None, Some(e)),
    };
    Ok(DongleInfo {
        serial,
        bcd_device: bcd,
        version,
        kind: RadioKind::identify(version),
        bus: device.bus_number(),
        address: device.address(),
        access_problem,
    })
}

/// Every Crazyradio on the machine, in bus order (the order `open_by_index` uses). A dongle
/// whose serial cannot be read is still listed, with the reason in `access_problem`.
pub fn list_dongles() -> Result<Vec<DongleInfo>, UsbError> {
    let ctx = context()?;
    crazyradios(&ctx)?.iter().map(describe).collect()
}

/// Open the `index`-th Crazyradio (0-based, order of [`list_dongles`]).
pub fn open_by_index(index: usize) -> Result<(RusbBackend, DeviceInfo), UsbError> {
    let ctx = context()?;
    let devices = crazyradios(&ctx)?;
    let count = devices.len();
    let device = devices.into_iter().nth(index).ok_or_else(|| {
        UsbError::NotFound(format!(
            "no Crazyradio number {index}: {count} found (is the dongle plugged in?)"
        ))
    })?;
    RusbBackend::open(device)
}

/// Open the Crazyradio whose serial number is `serial` (case-insensitive).
pub fn open_by_serial(serial: &str) -> Result<(RusbBackend, DeviceInfo), UsbError> {
    let ctx = context()?;
    let mut denied = false;
    for device in crazyradios(&ctx)? {
        match read_serial(&device) {
            Ok(Some(s)) if s.eq_ignore_ascii_case(serial) => return RusbBackend::open(device),
            Ok(_) => {}
            Err(UsbError::Access) => denied = true,
            Err(_) => {}
        }
    }
    if denied {
        return Err(UsbError::Access);
    }
    Err(UsbError::NotFound(format!(
        "no Crazyradio with serial {serial}"
    )))
}

/// An opened Crazyradio.
pub struct RusbBackend {
    handle: rusb::DeviceHandle<rusb::Context>,
}

impl std::fmt::Debug for RusbBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = self.handle.device();
        write!(
            f,
            "RusbBackend(bus {} address {})",
            d.bus_number(),
            d.address()
        )
    }
}

impl RusbBackend {
    fn open(device: rusb::Device<rusb::Context>) -> Result<(RusbBackend, DeviceInfo), UsbError> {
        let desc = device.device_descriptor().map_err(map_error)?;
        let handle = device.open().map_err(map_error)?;
        handle.set_active_configuration(1).map_err(map_error)?;
        if cfg!(target_os = "linux") {
            // cflib resets on Linux so a dongle left mid-transfer starts clean.
            match handle.reset() {
                Ok(()) | Err(rusb::Error::NotSupported) => {}
                Err(rusb::Error::NotFound) => {
                    // libusb: the device re-enumerated and this handle is stale.
                    return Err(UsbError::Other(
                        "the Crazyradio re-enumerated during its USB reset; open it again".into(),
                    ));
                }
                Err(e) => return Err(map_error(e)),
            }
        }
        handle.claim_interface(0).map_err(map_error)?;
        let serial = handle.read_serial_number_string_ascii(&desc).ok();
        let info = DeviceInfo {
            vendor_id: desc.vendor_id(),
            product_id: desc.product_id(),
            bcd_device: bcd_of(desc.device_version()),
            serial,
            location: format!("bus {} address {}", device.bus_number(), device.address()),
        };
        Ok((RusbBackend { handle }, info))
    }
}

impl UsbBackend for RusbBackend {
    fn control_out(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.handle
            .write_control(REQ_OUT, request, value, index, data, timeout)
            .map_err(map_error)
    }

    fn control_in(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.handle
            .read_control(REQ_IN, request, value, index, buf, timeout)
            .map_err(map_error)
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.handle
            .write_bulk(endpoint, data, timeout)
            .map_err(map_error)
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        self.handle
            .read_bulk(endpoint, buf, timeout)
            .map_err(map_error)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listing_on_this_machine_never_panics() {
        // No USB hardware here, maybe no usbfs: an empty list or a clean Unavailable error.
        match list_dongles() {
            Ok(list) => {
                for d in &list {
                    assert_eq!(FirmwareVersion::from_bcd(d.bcd_device), d.version);
                }
            }
            Err(UsbError::Unavailable(msg)) => {
                let shown = UsbError::Unavailable(msg).to_string();
                assert!(shown.starts_with(
                    "USB is not available on this machine (libusb could not initialise)"
                ));
            }
            Err(e) => panic!("unexpected error listing dongles: {e}"),
        }
    }

    #[test]
    fn opening_a_missing_dongle_is_a_clean_error() {
        match open_by_serial("DOESNOTEXIST") {
            Err(UsbError::NotFound(_) | UsbError::Unavailable(_) | UsbError::Access) => {}
            Err(e) => panic!("unexpected error: {e}"),
            Ok(_) => {}
        }
        if let Err(e) = open_by_index(usize::MAX) {
            assert!(matches!(
                e,
                UsbError::NotFound(_) | UsbError::Unavailable(_)
            ));
        }
    }

    #[test]
    fn errors_map_as_documented() {
        assert_eq!(map_error(rusb::Error::Timeout), UsbError::Timeout);
        assert_eq!(map_error(rusb::Error::Pipe), UsbError::Stall);
        assert_eq!(map_error(rusb::Error::NoDevice), UsbError::NoDevice);
        assert_eq!(map_error(rusb::Error::Access), UsbError::Access);
        assert!(
            map_error(rusb::Error::Access)
                .to_string()
                .contains("99-crazyradio.rules")
        );
        assert!(matches!(map_error(rusb::Error::Io), UsbError::Other(_)));
        assert!(
            map_error(rusb::Error::Busy)
                .to_string()
                .contains("another program")
        );
    }

    #[test]
    fn bcd_round_trips_through_rusb_version() {
        for bcd in [0x9955u16, 0x0053, 0x0504, 0x0510, 0x0100] {
            assert_eq!(bcd_of(rusb::Version::from_bcd(bcd)), bcd);
        }
    }
}
