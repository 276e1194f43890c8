//! Radio settings shared by the driver, the URIs and the emulated dongle (here, below the
//! radio crate, so that configuration validation can parse URIs without a USB stack;
//! `streamline-radio` re-exports this module as `types`).

use std::fmt;
use std::str::FromStr;
use thiserror::Error;

/// Over-the-air data rate of the nRF24 link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DataRate {
    /// 250 kbit/s (not transmitted by the Crazyradio 2.0).
    Rate250K,
    /// 1 Mbit/s.
    Rate1M,
    /// 2 Mbit/s (firmware default).
    Rate2M,
}

impl DataRate {
    /// wValue of SET_DATA_RATE: 0 = 250 kbit/s, 1 = 1 Mbit/s, 2 = 2 Mbit/s.
    pub const fn as_u8(self) -> u8 {
        match self {
            DataRate::Rate250K => 0,
            DataRate::Rate1M => 1,
            DataRate::Rate2M => 2,
        }
    }

    /// The rate for a SET_DATA_RATE value, `None` for values the firmware ignores (>= 3).
    pub const fn from_u8(v: u8) -> Option<DataRate> {
        match v {
            0 => Some(DataRate::Rate250K),
            1 => Some(DataRate::Rate1M),
            2 => Some(DataRate::Rate2M),
            _ => None,
        }
    }

    /// URI spelling: `250K`, `1M`, `2M`.
    pub const fn as_str(self) -> &'static str {
        match self {
            DataRate::Rate250K => "250K",
            DataRate::Rate1M => "1M",
            DataRate::Rate2M => "2M",
        }
    }
}

impl fmt::Display for DataRate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A data rate string that is not `250K`, `1M` or `2M`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("data rate {0:?} is not one of 250K, 1M, 2M")]
pub struct BadDataRate(pub String);

impl FromStr for DataRate {
    type Err = BadDataRate;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_uppercase().as_str() {
            "250K" => Ok(DataRate::Rate250K),
            "1M" => Ok(DataRate::Rate1M),
            "2M" => Ok(DataRate::Rate2M),
            _ => Err(BadDataRate(s.to_string())),
        }
    }
}

/// A 5-byte radio address, most significant byte first (URI and USB order:
/// `E7E7E7E701` is `[0xE7, 0xE7, 0xE7, 0xE7, 0x01]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Address(pub [u8; 5]);

impl Address {
    /// The firmware default address E7E7E7E7E7.
    pub const DEFAULT: Address = Address([0xE7; 5]);
    /// The broadcast address FFE7E7E7E7 that every Crazyflie listens on and never acks.
    pub const BROADCAST: Address = Address([0xFF, 0xE7, 0xE7, 0xE7, 0xE7]);

    /// The address for the low 40 bits of `v` (so `0xE7E7E7E701`).
    pub const fn from_u64(v: u64) -> Address {
        let b = v.to_be_bytes();
        Address([b[3], b[4], b[5], b[6], b[7]])
    }

    /// The address as a number.
    pub const fn as_u64(self) -> u64 {
        let a = self.0;
        u64::from_be_bytes([0, 0, 0, a[0], a[1], a[2], a[3], a[4]])
    }

    /// Last (least significant) byte: the id packed localization uses for this Crazyflie.
    pub const fn last_byte(self) -> u8 {
        self.0[4]
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for b in self.0 {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

/// An address string that is not 1 to 10 hex digits.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("radio address {0:?} is not 1 to 10 hexadecimal digits")]
pub struct BadAddress(pub String);

impl FromStr for Address {
    type Err = BadAddress;
    /// Parse hex; short addresses are zero-padded on the left, as cflib does (`1` is
    /// `0000000001`). An optional `0x` prefix is accepted.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let digits = s
            .strip_prefix("0x")
            .or_else(|| s.strip_prefix("0X"))
            .unwrap_or(s);
        if digits.is_empty() || digits.len() > 10 || !digits.bytes().all(|b| b.is_ascii_hexdigit())
        {
            return Err(BadAddress(s.to_string()));
        }
        u64::from_str_radix(digits, 16)
            .map(Address::from_u64)
            .map_err(|_| BadAddress(s.to_string()))
    }
}

/// Highest channel the nRF24 and the PA accept (2400 + 125 MHz).
pub const MAX_CHANNEL: u8 = 125;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn address_parsing_pads_like_cflib() {
        assert_eq!(
            "E7E7E7E701".parse::<Address>().unwrap().0,
            [0xE7, 0xE7, 0xE7, 0xE7, 0x01]
        );
        assert_eq!("1".parse::<Address>().unwrap().0, [0, 0, 0, 0, 1]);
        assert!("".parse::<Address>().is_err());
        assert!("E7E7E7E7E7E7".parse::<Address>().is_err());
        assert!("zz".parse::<Address>().is_err());
        assert_eq!(Address::BROADCAST.to_string(), "FFE7E7E7E7");
        assert_eq!(Address::from_u64(0xE7E7E7E701).last_byte(), 1);
    }

    #[test]
    fn data_rate_round_trip() {
        for r in [DataRate::Rate250K, DataRate::Rate1M, DataRate::Rate2M] {
            assert_eq!(r.as_str().parse::<DataRate>().unwrap(), r);
            assert_eq!(DataRate::from_u8(r.as_u8()), Some(r));
        }
        assert_eq!(DataRate::from_u8(3), None);
        assert!("3M".parse::<DataRate>().is_err());
    }
}
