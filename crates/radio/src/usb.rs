//! The hardware seam: four USB transfers with timeouts.
//!
//! The Crazyradio speaks vendor control requests on endpoint 0 (bmRequestType 0x40 out, 0xC0
//! in, device recipient) and bulk transfers on endpoints 0x01 (out) and 0x81 (in). The real
//! backend ([`crate::rusb_backend::RusbBackend`]) and the emulated dongle
//! ([`crate::emulated::EmulatedDongle`]) both implement [`UsbBackend`], so the driver above it is
//! the same code in a dry run and in the air.

use std::time::Duration;
use thiserror::Error;

/// Vendor ID of the Crazyradio PA and of the Crazyradio 2.0 in its default compatible build.
pub const CRAZYRADIO_VID: u16 = 0x1915;
/// Product ID of the Crazyradio PA and of the Crazyradio 2.0 in its default compatible build.
pub const CRAZYRADIO_PID: u16 = 0x7777;
/// Bulk OUT endpoint (host to dongle).
pub const EP_OUT: u8 = 0x01;
/// Bulk IN endpoint (dongle to host).
pub const EP_IN: u8 = 0x81;

/// The udev rule that gives non-root users access to Crazyradio dongles on Linux.
pub const UDEV_RULE: &str = r#"SUBSYSTEM=="usb", ATTRS{idVendor}=="1915", ATTRS{idProduct}=="7777", MODE="0664", GROUP="plugdev""#;

/// Errors from a USB transfer or from finding a device.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum UsbError {
    /// The transfer did not complete within its timeout.
    #[error("USB transfer timed out")]
    Timeout,
    /// The device stalled the request (unsupported request or value).
    #[error("USB request stalled by the device (request not supported)")]
    Stall,
    /// The device went away.
    #[error("Crazyradio disconnected")]
    NoDevice,
    /// The OS refused access to the device.
    #[error(
        "permission denied opening the Crazyradio; on Linux install this udev rule as \
         /etc/udev/rules.d/99-crazyradio.rules, then run `sudo udevadm control --reload-rules && \
         sudo udevadm trigger` and replug the dongle (your user must be in group plugdev):\n  {}",
        UDEV_RULE
    )]
    Access,
    /// libusb could not start on this machine (no USB subsystem, e.g. in a container).
    #[error("USB is not available on this machine (libusb could not initialise): {0}")]
    Unavailable(String),
    /// No dongle matched the request.
    #[error("{0}")]
    NotFound(String),
    /// Any other USB failure, with libusb's description.
    #[error("USB error: {0}")]
    Other(String),
}

/// Descriptor facts about an opened dongle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    /// USB vendor id.
    pub vendor_id: u16,
    /// USB product id.
    pub product_id: u16,
    /// Raw bcdDevice from the device descriptor, e.g. 0x9955 (PA "99.55") or 0x0504
    /// (Crazyradio 2.0 "5.4").
    pub bcd_device: u16,
    /// Serial number string (the chip id), if the device reports one.
    pub serial: Option<String>,
    /// Bus number and address, for messages.
    pub location: String,
}

/// Four USB transfers against one opened device. Methods block for at most `timeout`.
///
/// Control requests are vendor requests to the device: the implementation adds bmRequestType
/// 0x40 (out) or 0xC0 (in).
pub trait UsbBackend: Send {
    /// Vendor control request, host to device, with an optional data stage. Returns bytes sent.
    fn control_out(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;

    /// Vendor control request, device to host. Returns bytes received into `buf`.
    fn control_in(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;

    /// Bulk transfer to `endpoint` ([`EP_OUT`]). Returns bytes sent.
    fn bulk_out(&mut self, endpoint: u8, data: &[u8], timeout: Duration)
    -> Result<usize, UsbError>;

    /// Bulk transfer from `endpoint` ([`EP_IN`]) into `buf`. Returns bytes received.
    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError>;
}

impl<B: UsbBackend + ?Sized> UsbBackend for Box<B> {
    fn control_out(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        (**self).control_out(request, value, index, data, timeout)
    }

    fn control_in(
        &mut self,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        (**self).control_in(request, value, index, buf, timeout)
    }

    fn bulk_out(
        &mut self,
        endpoint: u8,
        data: &[u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        (**self).bulk_out(endpoint, data, timeout)
    }

    fn bulk_in(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> Result<usize, UsbError> {
        (**self).bulk_in(endpoint, buf, timeout)
    }
}
