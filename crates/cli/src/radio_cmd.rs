//! `streamline radio ...`: the dongles and the Crazyflies they can reach.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::RangeInclusive;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, anyhow};
use streamline_core::Clock;
use streamline_crtp::pcap::{Direction, Medium, PcapRecord, PcapWriter};
use streamline_radio::crazyradio::{Crazyradio, Target};
use streamline_radio::emulated::{Air, EchoPeer, EmulatedConfig, EmulatedDongle};
use streamline_radio::rusb_backend;
use streamline_radio::{Address, DataRate, MAX_CHANNEL, MonotonicClock, UsbBackend};

/// `radio list`: every Crazyradio with serial and firmware.
pub fn list(out: &mut dyn Write) -> Result<()> {
    let dongles = rusb_backend::list_dongles()?;
    if dongles.is_empty() {
        writeln!(
            out,
            "no Crazyradio found (USB 1915:7777); plug one in, or try `streamline radio scan --emulated`"
        )?;
        return Ok(());
    }
    writeln!(
        out,
        "{:<3} {:<16} {:<26} {:<8} usb",
        "#", "kind", "serial", "firmware"
    )?;
    for (i, d) in dongles.iter().enumerate() {
        let serial = d.serial.clone().unwrap_or_else(|| "?".into());
        writeln!(
            out,
            "{i:<3} {:<16} {serial:<26} {:<8} bus {} addr {}",
            d.kind.to_string(),
            d.version.to_string(),
            d.bus,
            d.address
        )?;
        if let Some(p) = &d.access_problem {
            writeln!(out, "    cannot open this dongle: {p}")?;
        }
    }
    Ok(())
}

/// Options of `radio scan`.
#[derive(Debug, Clone)]
pub struct ScanRequest {
    /// index or serial
    pub dongle: String,
    /// `A-B` or `N`
    pub channels: String,
    /// comma-separated rates
    pub rates: String,
    /// hex address
    pub address: String,
    /// use the emulated dongle
    pub emulated: bool,
    /// capture file
    pub capture: Option<PathBuf>,
}

/// Parse `A-B` or `N` into a channel range within 0..=125.
pub fn parse_channels(s: &str) -> Result<RangeInclusive<u8>> {
    let bad = || {
        anyhow!(
            "--channels {s:?}: expected a channel or a range A-B with 0 <= A <= B <= {MAX_CHANNEL}"
        )
    };
    let (a, b) = match s.split_once('-') {
        Some((a, b)) => (a.trim(), b.trim()),
        None => (s.trim(), s.trim()),
    };
    let a: u8 = a.parse().map_err(|_| bad())?;
    let b: u8 = b.parse().map_err(|_| bad())?;
    if a > b || b > MAX_CHANNEL {
        return Err(bad());
    }
    Ok(a..=b)
}

/// Parse a comma-separated list of data rates.
pub fn parse_rates(s: &str) -> Result<Vec<DataRate>> {
    s.split(',')
        .map(|r| {
            r.trim()
                .parse::<DataRate>()
                .map_err(|e| anyhow!("--rates {s:?}: {e}"))
        })
        .collect()
}

/// Channels, rates and addresses where the emulated scan finds Crazyflies.
const EMULATED_PEERS: [(u8, DataRate); 3] = [
    (20, DataRate::Rate2M),
    (80, DataRate::Rate2M),
    (60, DataRate::Rate1M),
];

/// `radio scan`.
pub fn scan(req: &ScanRequest, out: &mut dyn Write) -> Result<()> {
    let channels = parse_channels(&req.channels)?;
    let rates = parse_rates(&req.rates)?;
    let address: Address = req.address.parse().map_err(|e| anyhow!("--address: {e}"))?;
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut capture = match &req.capture {
        Some(path) => {
            let f = File::create(path)
                .with_context(|| format!("cannot create capture file {}", path.display()))?;
            let epoch = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap_or(Duration::ZERO);
            Some(PcapWriter::new(BufWriter::new(f), epoch)?)
        }
        None => None,
    };
    let mut sink = |r: PcapRecord| -> Result<()> {
        if let Some(w) = capture.as_mut() {
            w.write(&r)?;
        }
        Ok(())
    };
    let found = if req.emulated {
        let air = Air::new();
        for (channel, rate) in EMULATED_PEERS {
            let (_, peer) = EchoPeer::shared();
            air.add_peer(
                Target {
                    channel,
                    rate,
                    address: Address::DEFAULT,
                },
                peer,
            );
        }
        let dongle = EmulatedDongle::new(EmulatedConfig::default(), Arc::clone(&clock), air);
        let info = dongle.device_info();
        writeln!(
            out,
            "emulated Crazyradio PA ({} emulated Crazyflies at address {}: {})",
            EMULATED_PEERS.len(),
            Address::DEFAULT,
            EMULATED_PEERS
                .iter()
                .map(|(c, r)| format!("channel {c} {r}"))
                .collect::<Vec<_>>()
                .join(", ")
        )?;
        let radio = Crazyradio::new(dongle, info)?;
        scan_with(
            radio, "0", &channels, &rates, address, &*clock, &mut sink, out,
        )?
    } else {
        let (backend, info) = match req.dongle.parse::<usize>() {
            Ok(i) => rusb_backend::open_by_index(i)?,
            Err(_) => rusb_backend::open_by_serial(&req.dongle)?,
        };
        let radio = Crazyradio::new(backend, info)?;
        scan_with(
            radio,
            &req.dongle,
            &channels,
            &rates,
            address,
            &*clock,
            &mut sink,
            out,
        )?
    };
    if let Some(w) = capture.as_mut() {
        w.flush()?;
    }
    if found == 0 {
        writeln!(
            out,
            "no Crazyflie answered; check that it is on, and its channel, rate and address"
        )?;
    }
    if let Some(p) = &req.capture {
        writeln!(out, "capture written to {}", p.display())?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn scan_with<B: UsbBackend>(
    mut radio: Crazyradio<B>,
    dongle: &str,
    channels: &RangeInclusive<u8>,
    rates: &[DataRate],
    address: Address,
    clock: &dyn Clock,
    sink: &mut dyn FnMut(PcapRecord) -> Result<()>,
    out: &mut dyn Write,
) -> Result<usize> {
    writeln!(
        out,
        "scanning with {} firmware {} (serial {}): channels {}-{}, rates {}, address {}",
        radio.kind(),
        radio.version(),
        radio.info().serial.as_deref().unwrap_or("?"),
        channels.start(),
        channels.end(),
        rates
            .iter()
            .map(|r| r.to_string())
            .collect::<Vec<_>>()
            .join(","),
        address
    )?;
    // One retry per channel, as cflib scans: an absent Crazyflie costs one attempt, not four.
    radio.set_arc(1)?;
    let max = radio.features().max_channel;
    let mut found = 0;
    for &rate in rates {
        if rate == DataRate::Rate250K && !radio.features().rate_250k {
            writeln!(out, "  {rate}: not transmitted by this dongle, skipped")?;
            continue;
        }
        for channel in channels.clone().filter(|&c| c <= max) {
            let target = Target {
                channel,
                rate,
                address,
            };
            let medium = Medium::Radio {
                address: address.0,
                channel,
            };
            let null = [0xFFu8];
            sink(PcapRecord {
                timestamp: clock.now(),
                direction: Direction::Uplink,
                medium,
                device: 0,
                data: null.to_vec(),
            })?;
            let ack = radio.send_to(&target, &null)?;
            if ack.received {
                if !ack.payload().is_empty() {
                    sink(PcapRecord {
                        timestamp: clock.now(),
                        direction: Direction::Downlink,
                        medium,
                        device: 0,
                        data: ack.payload().to_vec(),
                    })?;
                }
                found += 1;
                writeln!(
                    out,
                    "  radio://{dongle}/{channel}/{rate}/{address}   retries {}{}",
                    ack.retries,
                    if ack.power_detector {
                        ", strong signal"
                    } else {
                        ""
                    }
                )?;
            }
        }
    }
    radio.set_arc(3)?;
    if found > 0 {
        writeln!(out, "{found} Crazyflie(s) answered")?;
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_ranges() {
        assert_eq!(parse_channels("0-125").unwrap(), 0..=125);
        assert_eq!(parse_channels("80").unwrap(), 80..=80);
        assert!(parse_channels("126").is_err());
        assert!(parse_channels("9-3").is_err());
        assert!(parse_channels("a-b").is_err());
        assert_eq!(
            parse_rates("2M, 1M").unwrap(),
            vec![DataRate::Rate2M, DataRate::Rate1M]
        );
        assert!(parse_rates("3M").is_err());
    }
}
