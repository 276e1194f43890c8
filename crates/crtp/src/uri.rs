//! Link URIs: which Crazyflie to talk to and over what.
//!
//! Two schemes, both accepted wherever a Crazyflie is named (fleet files, the command line):
//!
//! # `radio://<dongle>/<channel>[/<rate>[/<address>]][?<options>]`
//!
//! | part | allowed | when omitted |
//! |---|---|---|
//! | dongle | an index (`0`, fewer than 10 digits, at most 65535) or a dongle serial (letters and digits; 10 or more digits also count as a serial, as in cflib) | required |
//! | channel | `0..=125` (2400 + channel MHz) | required: `radio://0` is an error, as in cflib |
//! | rate | `250K`, `1M`, `2M` (any case) | `2M` |
//! | address | 1 to 10 hex digits, zero-padded on the left (`1` is `0000000001`) | `E7E7E7E7E7` |
//! | `safelink=0\|1` | safelink sequence bits on (1) or off (0) | `1` |
//! | `rate_limit=<n>` | at most `n` packets per second (`n` >= 1), cflib's option | no limit |
//!
//! The address cannot be given without the rate before it (the path is positional). One
//! trailing `/` and an empty query (`?`) are tolerated. Unknown options are an error that lists
//! the known ones, so a typo never silently falls back to a default.
//!
//! Sources: cflib 0.1.34 `crtp/radiodriver.py` `parse_uri` (index vs serial rule, left
//! padding of the address, `rate_limit`, the defaults; see the protocol reference §2.1 and the
//! executed vectors in §9.1); crazyflie-link-rs `crazyradio_connection.rs` and
//! crazyflie-link-cpp `src/Connection.cpp` for `safelink` (default 1). Unlike cflib, an unknown
//! rate is an error here, not a silent 2M.
//!
//! # `udp://<host>[:<port>]`
//!
//! `host` is an IPv4 address, a bracketed IPv6 address (`[::1]`) or a host name (labels of
//! letters, digits, `-` and `_`, stored lower case); `port` is `1..=65535` and defaults to
//! [`CRAZYSIM_BASE_PORT`] (19850) when omitted. No path and no options. CrazySim and cflib's
//! `UdpDriver` serve the `k`-th Crazyflie, counted from 0, on port `19850 + k`
//! ([`UdpUri::crazysim`]; `streamline sim serve` puts the first on the base port); cflib's scan
//! probes ports 19850..=19859 (cflib 0.1.34: `crtp/udpdriver.py`).
//!
//! # Canonical form
//!
//! [`Display`](fmt::Display) writes every part explicitly and options only when they differ
//! from their defaults: `radio://0/80/250K/1` prints as `radio://0/80/250K/0000000001`,
//! `udp://LOCALHOST` as `udp://localhost:19850`. Parsing the printed form gives back the same
//! value.
//!
//! ```
//! use streamline_crtp::uri::LinkUri;
//!
//! let uri: LinkUri = "radio://0/80/250K/1".parse().unwrap();
//! assert_eq!(uri.to_string(), "radio://0/80/250K/0000000001");
//! let err = "radio://0/130/2M/E7E7E7E7E7".parse::<LinkUri>().unwrap_err();
//! assert_eq!(err.to_string(), "radio://0/130/2M/E7E7E7E7E7: channel 130 is out of range 0..=125");
//! ```

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr};
use std::num::NonZeroU32;
use std::str::FromStr;

use thiserror::Error;

use crate::radio_types::{Address, DataRate, MAX_CHANNEL};

/// UDP port of the first simulated Crazyflie (CrazySim, cflib `UdpDriver`); the `k`-th, counted
/// from 0, is on `19850 + k`.
pub const CRAZYSIM_BASE_PORT: u16 = 19850;

/// The query options a `radio://` URI accepts, as listed in errors.
pub const RADIO_OPTIONS: &str = "safelink, rate_limit";

/// Longest dongle serial accepted, characters (Crazyradio serials are 10 or 12 hex digits).
const MAX_SERIAL_LEN: usize = 32;

/// Longest host name accepted, characters (the DNS limit).
const MAX_HOST_LEN: usize = 253;

/// A URI that could not be parsed: the whole input and what is wrong with which part.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{uri}: {kind}")]
pub struct UriError {
    /// The input as given.
    pub uri: String,
    /// Which part is wrong, and what is allowed there.
    pub kind: UriErrorKind,
}

/// What is wrong with a URI, naming the part and what it may hold.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum UriErrorKind {
    /// No `scheme://` prefix at all.
    #[error(
        "not a link URI (expected radio://<dongle>/<channel>/<rate>/<address> or udp://<host>:<port>)"
    )]
    NotAUri,
    /// A scheme other than `radio` or `udp`.
    #[error("unknown scheme '{0}' (expected radio:// or udp://)")]
    UnknownScheme(String),
    /// A valid URI of the other scheme where one scheme was required.
    #[error("expected a {expected}:// URI")]
    WrongScheme {
        /// the scheme that was required
        expected: &'static str,
    },
    /// Nothing between `radio://` and the first `/`.
    #[error("missing dongle (expected an index such as 0 or a dongle serial)")]
    MissingDongle,
    /// A dongle that is neither an index nor a serial.
    #[error(
        "dongle '{0}' is neither an index (0..=65535) nor a serial (letters and digits, at most 32)"
    )]
    BadDongle(String),
    /// No channel after the dongle.
    #[error("missing channel (expected radio://<dongle>/<channel>, channel 0..=125)")]
    MissingChannel,
    /// A channel that is not a decimal number.
    #[error("channel '{0}' is not a number (expected 0..=125)")]
    BadChannel(String),
    /// A channel above [`MAX_CHANNEL`].
    #[error("channel {0} is out of range 0..=125")]
    ChannelOutOfRange(String),
    /// A data rate other than 250K, 1M, 2M.
    #[error("data rate '{0}' is not one of 250K, 1M, 2M")]
    BadDataRate(String),
    /// An address that is not 1 to 10 hex digits.
    #[error("address '{0}' is not 1 to 10 hexadecimal digits")]
    BadAddress(String),
    /// An empty path segment (`//`).
    #[error("empty path segment (expected radio://<dongle>/<channel>[/<rate>[/<address>]])")]
    EmptySegment,
    /// Path segments after the address.
    #[error(
        "unexpected '{0}' after the address (expected radio://<dongle>/<channel>[/<rate>[/<address>]])"
    )]
    TrailingPath(String),
    /// A query option this crate does not know.
    #[error("unknown option '{name}' (known options: {known})")]
    UnknownOption {
        /// the option name as given
        name: String,
        /// the options that are accepted, comma separated
        known: &'static str,
    },
    /// An option given twice.
    #[error("option '{0}' is given more than once")]
    DuplicateOption(String),
    /// An option value that is not allowed.
    #[error("option {name}={value} is invalid (expected {expected})")]
    BadOptionValue {
        /// option name
        name: &'static str,
        /// value as given (empty when the `=value` part is missing)
        value: String,
        /// what is allowed
        expected: &'static str,
    },
    /// Nothing between `udp://` and the port.
    #[error("missing host (expected udp://<host>:<port>)")]
    MissingHost,
    /// A host that is neither an IP address nor a host name.
    #[error("host '{host}' is invalid: {reason}")]
    BadHost {
        /// the host as given
        host: String,
        /// why it is rejected
        reason: &'static str,
    },
    /// A port that is not a decimal number.
    #[error("port '{0}' is not a number (expected 1..=65535)")]
    BadPort(String),
    /// Port 0 or above 65535.
    #[error("port {0} is out of range 1..=65535")]
    PortOutOfRange(String),
    /// A path or query after a UDP host and port.
    #[error(
        "unexpected '{0}' after the port (udp URIs are udp://<host>:<port>, no path or options)"
    )]
    UdpTrailing(String),
}

/// Which Crazyradio a `radio://` URI names.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Dongle {
    /// The n-th dongle found on the USB bus.
    Index(u16),
    /// The dongle with this serial number (stored upper case, as cflib compares it).
    Serial(String),
}

impl Dongle {
    /// Parse the dongle part: fewer than 10 digits is an index, anything else alphanumeric is a
    /// serial (cflib: `crtp/radiodriver.py` `parse_uri`).
    fn parse(s: &str) -> Result<Dongle, UriErrorKind> {
        if s.is_empty() {
            return Err(UriErrorKind::MissingDongle);
        }
        if s.len() < 10 && s.bytes().all(|b| b.is_ascii_digit()) {
            return s
                .parse::<u16>()
                .map(Dongle::Index)
                .map_err(|_| UriErrorKind::BadDongle(s.to_string()));
        }
        Dongle::serial(s)
    }

    /// A serial dongle; `s` must be 1..=32 ASCII letters and digits, and not a short number
    /// (which would print back as an index).
    pub fn serial(s: &str) -> Result<Dongle, UriErrorKind> {
        let all_digits = s.bytes().all(|b| b.is_ascii_digit());
        if s.is_empty()
            || s.len() > MAX_SERIAL_LEN
            || !s.bytes().all(|b| b.is_ascii_alphanumeric())
            || (all_digits && s.len() < 10)
        {
            return Err(UriErrorKind::BadDongle(s.to_string()));
        }
        Ok(Dongle::Serial(s.to_ascii_uppercase()))
    }
}

impl fmt::Display for Dongle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dongle::Index(i) => write!(f, "{i}"),
            Dongle::Serial(s) => f.write_str(s),
        }
    }
}

/// A parsed `radio://` URI. Every value is valid: the channel is at most [`MAX_CHANNEL`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RadioUri {
    dongle: Dongle,
    channel: u8,
    rate: DataRate,
    address: Address,
    safelink: bool,
    rate_limit: Option<NonZeroU32>,
}

impl RadioUri {
    /// A URI with safelink on and no rate limit; fails for a channel above [`MAX_CHANNEL`].
    pub fn new(
        dongle: Dongle,
        channel: u8,
        rate: DataRate,
        address: Address,
    ) -> Result<RadioUri, UriErrorKind> {
        if channel > MAX_CHANNEL {
            return Err(UriErrorKind::ChannelOutOfRange(channel.to_string()));
        }
        Ok(RadioUri {
            dongle,
            channel,
            rate,
            address,
            safelink: true,
            rate_limit: None,
        })
    }

    /// This URI with safelink switched on or off.
    pub fn with_safelink(mut self, on: bool) -> RadioUri {
        self.safelink = on;
        self
    }

    /// This URI with a packet rate limit (packets per second), or none.
    pub fn with_rate_limit(mut self, limit: Option<NonZeroU32>) -> RadioUri {
        self.rate_limit = limit;
        self
    }

    /// Which dongle.
    pub fn dongle(&self) -> &Dongle {
        &self.dongle
    }

    /// Radio channel, 0..=125 (frequency 2400 + channel MHz).
    pub fn channel(&self) -> u8 {
        self.channel
    }

    /// Over-the-air data rate.
    pub fn rate(&self) -> DataRate {
        self.rate
    }

    /// The Crazyflie's radio address.
    pub fn address(&self) -> Address {
        self.address
    }

    /// Whether the link uses safelink sequence bits (default true).
    pub fn safelink(&self) -> bool {
        self.safelink
    }

    /// Most packets per second to send, `None` for no limit (cflib `rate_limit`).
    pub fn rate_limit(&self) -> Option<NonZeroU32> {
        self.rate_limit
    }

    /// Parse everything after `radio://`.
    fn parse_rest(rest: &str) -> Result<RadioUri, UriErrorKind> {
        let (path, query) = match rest.split_once('?') {
            Some((p, q)) => (p, Some(q)),
            None => (rest, None),
        };
        // One trailing slash is tolerated, as cflib strips them.
        let path = path.strip_suffix('/').unwrap_or(path);
        let mut segments = path.split('/');
        let dongle = Dongle::parse(segments.next().unwrap_or(""))?;
        let channel = match segments.next() {
            None => return Err(UriErrorKind::MissingChannel),
            Some("") => return Err(UriErrorKind::EmptySegment),
            Some(s) => parse_channel(s)?,
        };
        let rate = match segments.next() {
            None => DataRate::Rate2M,
            Some("") => return Err(UriErrorKind::EmptySegment),
            Some(s) => s
                .parse::<DataRate>()
                .map_err(|_| UriErrorKind::BadDataRate(s.to_string()))?,
        };
        let address = match segments.next() {
            None => Address::DEFAULT,
            Some("") => return Err(UriErrorKind::EmptySegment),
            Some(s) => s
                .parse::<Address>()
                .map_err(|_| UriErrorKind::BadAddress(s.to_string()))?,
        };
        if segments.next().is_some() {
            let used = path.split('/').take(4).map(str::len).sum::<usize>() + 4;
            let extra = path.get(used..).unwrap_or("");
            return Err(UriErrorKind::TrailingPath(extra.to_string()));
        }
        let mut uri = RadioUri::new(dongle, channel, rate, address)?;
        if let Some(q) = query {
            uri.apply_query(q)?;
        }
        Ok(uri)
    }

    fn apply_query(&mut self, query: &str) -> Result<(), UriErrorKind> {
        let mut seen_safelink = false;
        let mut seen_rate_limit = false;
        for pair in query.split('&').filter(|p| !p.is_empty()) {
            let (name, value) = pair.split_once('=').unwrap_or((pair, ""));
            match name {
                "safelink" => {
                    if std::mem::replace(&mut seen_safelink, true) {
                        return Err(UriErrorKind::DuplicateOption(name.to_string()));
                    }
                    self.safelink = match value {
                        "0" => false,
                        "1" => true,
                        _ => {
                            return Err(UriErrorKind::BadOptionValue {
                                name: "safelink",
                                value: value.to_string(),
                                expected: "0 or 1",
                            });
                        }
                    };
                }
                "rate_limit" => {
                    if std::mem::replace(&mut seen_rate_limit, true) {
                        return Err(UriErrorKind::DuplicateOption(name.to_string()));
                    }
                    let ok = value.bytes().all(|b| b.is_ascii_digit());
                    let limit = ok
                        .then(|| value.parse::<NonZeroU32>().ok())
                        .flatten()
                        .ok_or_else(|| UriErrorKind::BadOptionValue {
                            name: "rate_limit",
                            value: value.to_string(),
                            expected: "packets per second, 1..=4294967295",
                        })?;
                    self.rate_limit = Some(limit);
                }
                _ => {
                    return Err(UriErrorKind::UnknownOption {
                        name: name.to_string(),
                        known: RADIO_OPTIONS,
                    });
                }
            }
        }
        Ok(())
    }
}

fn parse_channel(s: &str) -> Result<u8, UriErrorKind> {
    if !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(UriErrorKind::BadChannel(s.to_string()));
    }
    match s.parse::<u8>() {
        Ok(c) if c <= MAX_CHANNEL => Ok(c),
        // All digits but too big (for u8 or for the radio).
        _ => Err(UriErrorKind::ChannelOutOfRange(s.to_string())),
    }
}

impl fmt::Display for RadioUri {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "radio://{}/{}/{}/{}",
            self.dongle, self.channel, self.rate, self.address
        )?;
        let mut sep = '?';
        if !self.safelink {
            write!(f, "{sep}safelink=0")?;
            sep = '&';
        }
        if let Some(limit) = self.rate_limit {
            write!(f, "{sep}rate_limit={limit}")?;
        }
        Ok(())
    }
}

impl FromStr for RadioUri {
    type Err = UriError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.parse::<LinkUri>()? {
            LinkUri::Radio(r) => Ok(r),
            LinkUri::Udp(_) => Err(UriError {
                uri: s.to_string(),
                kind: UriErrorKind::WrongScheme { expected: "radio" },
            }),
        }
    }
}

/// A parsed `udp://` URI: a host (IP address or host name) and a port 1..=65535.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UdpUri {
    // Canonical: an IP address as `IpAddr` prints it, or a lower-case host name.
    host: String,
    port: u16,
}

impl UdpUri {
    /// A URI for `host` (IP address, without brackets for IPv6, or host name) and `port`.
    pub fn new(host: &str, port: u16) -> Result<UdpUri, UriErrorKind> {
        if port == 0 {
            return Err(UriErrorKind::PortOutOfRange("0".to_string()));
        }
        Ok(UdpUri {
            host: canonical_host(host)?,
            port,
        })
    }

    /// A URI for an IP address and port.
    pub fn from_ip(ip: IpAddr, port: u16) -> Result<UdpUri, UriErrorKind> {
        if port == 0 {
            return Err(UriErrorKind::PortOutOfRange("0".to_string()));
        }
        Ok(UdpUri {
            host: ip.to_string(),
            port,
        })
    }

    /// The `k`-th simulated Crazyflie on this machine, counted from 0:
    /// `udp://127.0.0.1:<19850 + k>`; `None` when the port would pass 65535.
    pub fn crazysim(k: u16) -> Option<UdpUri> {
        let port = CRAZYSIM_BASE_PORT.checked_add(k)?;
        Some(UdpUri {
            host: Ipv4Addr::LOCALHOST.to_string(),
            port,
        })
    }

    /// The host: an IP address (IPv6 without brackets) or a lower-case host name.
    pub fn host(&self) -> &str {
        &self.host
    }

    /// The host as an IP address, when it is one.
    pub fn ip(&self) -> Option<IpAddr> {
        self.host.parse().ok()
    }

    /// UDP port, 1..=65535.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Parse everything after `udp://`.
    fn parse_rest(rest: &str) -> Result<UdpUri, UriErrorKind> {
        let end = rest.find(['/', '?']).unwrap_or(rest.len());
        let (authority, trailing) = rest.split_at(end);
        // Tolerate one trailing slash, like the radio scheme; anything else is rejected.
        if !trailing.is_empty() && trailing != "/" {
            return Err(UriErrorKind::UdpTrailing(trailing.to_string()));
        }
        let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
            let (inside, after) = v6.split_once(']').ok_or_else(|| UriErrorKind::BadHost {
                host: authority.to_string(),
                reason: "missing ']' after an IPv6 address",
            })?;
            let ip = inside
                .parse::<Ipv6Addr>()
                .map_err(|_| UriErrorKind::BadHost {
                    host: inside.to_string(),
                    reason: "not an IPv6 address",
                })?;
            let port = match after {
                "" => None,
                p => Some(
                    p.strip_prefix(':')
                        .ok_or_else(|| UriErrorKind::UdpTrailing(p.to_string()))?,
                ),
            };
            (ip.to_string(), port)
        } else {
            let (h, p) = match authority.rsplit_once(':') {
                Some((h, p)) => (h, Some(p)),
                None => (authority, None),
            };
            if h.contains(':') {
                return Err(UriErrorKind::BadHost {
                    host: h.to_string(),
                    reason: "an IPv6 address must be in brackets, e.g. udp://[::1]:19850",
                });
            }
            (canonical_host(h)?, p)
        };
        let port = match port {
            None => CRAZYSIM_BASE_PORT,
            Some(p) => parse_port(p)?,
        };
        Ok(UdpUri { host, port })
    }
}

fn parse_port(s: &str) -> Result<u16, UriErrorKind> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(UriErrorKind::BadPort(s.to_string()));
    }
    match s.parse::<u16>() {
        Ok(p) if p > 0 => Ok(p),
        _ => Err(UriErrorKind::PortOutOfRange(s.to_string())),
    }
}

/// Validate a host and give its canonical spelling.
fn canonical_host(h: &str) -> Result<String, UriErrorKind> {
    if h.is_empty() {
        return Err(UriErrorKind::MissingHost);
    }
    if let Ok(ip) = h.parse::<IpAddr>() {
        return Ok(ip.to_string());
    }
    let bad = |reason| UriErrorKind::BadHost {
        host: h.to_string(),
        reason,
    };
    if h.contains(':') {
        return Err(bad(
            "an IPv6 address must be in brackets, e.g. udp://[::1]:19850",
        ));
    }
    if h.len() > MAX_HOST_LEN {
        return Err(bad("longer than 253 characters"));
    }
    let name = h.strip_suffix('.').unwrap_or(h);
    let mut last = "";
    for label in name.split('.') {
        let ok = (1..=63).contains(&label.len())
            && label
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
            && !label.starts_with('-')
            && !label.ends_with('-');
        if !ok {
            return Err(bad(
                "expected an IP address or a host name (labels of letters, digits, '-', '_')",
            ));
        }
        last = label;
    }
    // A numeric last label means a mistyped IPv4 address, not a name (RFC 3696 §2).
    if last.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad("not a valid IPv4 address"));
    }
    Ok(name.to_ascii_lowercase())
}

impl fmt::Display for UdpUri {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.host.contains(':') {
            write!(f, "udp://[{}]:{}", self.host, self.port)
        } else {
            write!(f, "udp://{}:{}", self.host, self.port)
        }
    }
}

impl FromStr for UdpUri {
    type Err = UriError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.parse::<LinkUri>()? {
            LinkUri::Udp(u) => Ok(u),
            LinkUri::Radio(_) => Err(UriError {
                uri: s.to_string(),
                kind: UriErrorKind::WrongScheme { expected: "udp" },
            }),
        }
    }
}

/// Any link to a Crazyflie: over a Crazyradio or over UDP (simulator).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum LinkUri {
    /// `radio://...`
    Radio(RadioUri),
    /// `udp://...`
    Udp(UdpUri),
}

impl FromStr for LinkUri {
    type Err = UriError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_link(s).map_err(|kind| UriError {
            uri: s.to_string(),
            kind,
        })
    }
}

fn parse_link(s: &str) -> Result<LinkUri, UriErrorKind> {
    let (scheme, rest) = s.split_once("://").ok_or(UriErrorKind::NotAUri)?;
    if scheme.eq_ignore_ascii_case("radio") {
        RadioUri::parse_rest(rest).map(LinkUri::Radio)
    } else if scheme.eq_ignore_ascii_case("udp") {
        UdpUri::parse_rest(rest).map(LinkUri::Udp)
    } else {
        Err(UriErrorKind::UnknownScheme(scheme.to_string()))
    }
}

impl fmt::Display for LinkUri {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkUri::Radio(r) => r.fmt(f),
            LinkUri::Udp(u) => u.fmt(f),
        }
    }
}

impl From<RadioUri> for LinkUri {
    fn from(r: RadioUri) -> LinkUri {
        LinkUri::Radio(r)
    }
}

impl From<UdpUri> for LinkUri {
    fn from(u: UdpUri) -> LinkUri {
        LinkUri::Udp(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn radio(s: &str) -> RadioUri {
        s.parse().unwrap()
    }

    fn kind(s: &str) -> UriErrorKind {
        s.parse::<LinkUri>().unwrap_err().kind
    }

    #[test]
    fn cflib_parse_uri_vectors() {
        // Protocol reference §9.1, cflib 0.1.34 RadioDriver.parse_uri.
        let r = radio("radio://0/80/2M/E7E7E7E701");
        assert_eq!(r.dongle(), &Dongle::Index(0));
        assert_eq!(r.channel(), 80);
        assert_eq!(r.rate(), DataRate::Rate2M);
        assert_eq!(r.address().0, [0xE7, 0xE7, 0xE7, 0xE7, 0x01]);
        assert_eq!(r.rate_limit(), None);

        let r = radio("radio://0/80/250K/1");
        assert_eq!(r.rate(), DataRate::Rate250K);
        assert_eq!(r.address().0, [0, 0, 0, 0, 1]);

        let r = radio("radio://0/60/1M/E7E7E7E7E7?rate_limit=100");
        assert_eq!(r.channel(), 60);
        assert_eq!(r.rate(), DataRate::Rate1M);
        assert_eq!(r.rate_limit(), NonZeroU32::new(100));

        assert_eq!(kind("radio://0"), UriErrorKind::MissingChannel);
    }

    #[test]
    fn omitted_parts_take_cflib_defaults() {
        let r = radio("radio://0/80");
        assert_eq!(
            (r.rate(), r.address()),
            (DataRate::Rate2M, Address::DEFAULT)
        );
        assert!(r.safelink());
        let r = radio("radio://1/80/1M");
        assert_eq!(
            (r.rate(), r.address()),
            (DataRate::Rate1M, Address::DEFAULT)
        );
        assert_eq!(r.dongle(), &Dongle::Index(1));
        // Tolerated: one trailing slash, an empty query, lower-case rate, upper-case scheme.
        assert_eq!(radio("radio://0/80/2M/E7E7E7E7E7/"), radio("radio://0/80"));
        assert_eq!(radio("radio://0/80?"), radio("radio://0/80"));
        assert_eq!(radio("RADIO://0/80/2m"), radio("radio://0/80"));
    }

    #[test]
    fn dongle_index_or_serial_like_cflib() {
        assert_eq!(radio("radio://007/80").dongle(), &Dongle::Index(7));
        assert_eq!(
            radio("radio://a1b2c3d4e5/80").dongle(),
            &Dongle::Serial("A1B2C3D4E5".into())
        );
        // Ten or more digits is a serial in cflib (`len(netloc) < 10 and isdigit()`).
        assert_eq!(
            radio("radio://0123456789/80").dongle(),
            &Dongle::Serial("0123456789".into())
        );
        assert_eq!(
            kind("radio://70000/80"),
            UriErrorKind::BadDongle("70000".into())
        );
        assert_eq!(
            kind("radio://ab-cd/80"),
            UriErrorKind::BadDongle("ab-cd".into())
        );
        assert_eq!(kind("radio:///80"), UriErrorKind::MissingDongle);
        assert!(
            Dongle::serial("123").is_err(),
            "would print back as an index"
        );
    }

    #[test]
    fn options_safelink_and_rate_limit() {
        let r = radio("radio://0/80/2M/E7E7E7E7E7?safelink=0&rate_limit=50");
        assert!(!r.safelink());
        assert_eq!(r.rate_limit(), NonZeroU32::new(50));
        assert!(radio("radio://0/80?safelink=1").safelink());
        assert_eq!(
            kind("radio://0/80?safelink=2"),
            UriErrorKind::BadOptionValue {
                name: "safelink",
                value: "2".into(),
                expected: "0 or 1"
            }
        );
        assert!(matches!(
            kind("radio://0/80?rate_limit=0"),
            UriErrorKind::BadOptionValue {
                name: "rate_limit",
                ..
            }
        ));
        assert!(matches!(
            kind("radio://0/80?rate_limit=+5"),
            UriErrorKind::BadOptionValue {
                name: "rate_limit",
                ..
            }
        ));
        assert!(matches!(
            kind("radio://0/80?safelink"),
            UriErrorKind::BadOptionValue {
                name: "safelink",
                ..
            }
        ));
        assert_eq!(
            kind("radio://0/80?safelink=0&safelink=1"),
            UriErrorKind::DuplicateOption("safelink".into())
        );
    }

    #[test]
    fn error_messages_name_the_part_and_the_allowed_values() {
        let msg = |s: &str| s.parse::<LinkUri>().unwrap_err().to_string();
        assert_eq!(
            msg("radio://0/130/2M/E7E7E7E7E7"),
            "radio://0/130/2M/E7E7E7E7E7: channel 130 is out of range 0..=125"
        );
        assert_eq!(
            msg("radoi://0/80"),
            "radoi://0/80: unknown scheme 'radoi' (expected radio:// or udp://)"
        );
        assert_eq!(
            msg("radio://0/80?ackfilter=1"),
            "radio://0/80?ackfilter=1: unknown option 'ackfilter' (known options: safelink, rate_limit)"
        );
        assert_eq!(
            msg("radio://0/80/3M"),
            "radio://0/80/3M: data rate '3M' is not one of 250K, 1M, 2M"
        );
        assert_eq!(
            msg("radio://0/80/2M/E7E7E7E7E7E7"),
            "radio://0/80/2M/E7E7E7E7E7E7: address 'E7E7E7E7E7E7' is not 1 to 10 hexadecimal digits"
        );
        assert_eq!(
            msg("radio://0/80/2M/E7/x/y"),
            "radio://0/80/2M/E7/x/y: unexpected 'x/y' after the address \
             (expected radio://<dongle>/<channel>[/<rate>[/<address>]])"
        );
        assert_eq!(
            msg("udp://127.0.0.1:0"),
            "udp://127.0.0.1:0: port 0 is out of range 1..=65535"
        );
        assert!(msg("radio://0/8x").contains("channel '8x' is not a number"));
        assert!(msg("radio://0/99999999999999999999").contains("out of range 0..=125"));
        assert!(msg("radio://0//2M").contains("empty path segment"));
        assert!(msg("localhost:19850").contains("not a link URI"));
    }

    #[test]
    fn udp_uris() {
        let u: UdpUri = "udp://127.0.0.1:19851".parse().unwrap();
        assert_eq!((u.host(), u.port()), ("127.0.0.1", 19851));
        assert_eq!(u.ip(), Some(IpAddr::V4(Ipv4Addr::LOCALHOST)));
        assert_eq!(UdpUri::crazysim(1), Some(u));
        assert_eq!(UdpUri::crazysim(u16::MAX), None);

        let u: UdpUri = "udp://Sim-Host.local".parse().unwrap();
        assert_eq!((u.host(), u.port()), ("sim-host.local", CRAZYSIM_BASE_PORT));
        assert_eq!(u.to_string(), "udp://sim-host.local:19850");

        let u: UdpUri = "udp://[::1]:20000".parse().unwrap();
        assert_eq!((u.host(), u.port()), ("::1", 20000));
        assert_eq!(u.to_string(), "udp://[::1]:20000");
        // cflib's CrazySim examples use the unspecified address.
        assert!("udp://0.0.0.0:19850".parse::<UdpUri>().is_ok());

        assert_eq!(kind("udp://:19850"), UriErrorKind::MissingHost);
        assert_eq!(
            kind("udp://h:65536"),
            UriErrorKind::PortOutOfRange("65536".into())
        );
        assert_eq!(kind("udp://h:"), UriErrorKind::BadPort(String::new()));
        assert_eq!(kind("udp://h:x1"), UriErrorKind::BadPort("x1".into()));
        assert!(matches!(kind("udp://::1:5"), UriErrorKind::BadHost { .. }));
        assert!(matches!(
            kind("udp://256.0.0.1:5"),
            UriErrorKind::BadHost { .. }
        ));
        assert!(matches!(kind("udp://a..b:5"), UriErrorKind::BadHost { .. }));
        assert!(matches!(kind("udp://[::1:5"), UriErrorKind::BadHost { .. }));
        assert!(matches!(kind("udp://h:5/cf"), UriErrorKind::UdpTrailing(_)));
        assert!(matches!(
            kind("udp://h:5?x=1"),
            UriErrorKind::UdpTrailing(_)
        ));
        assert_eq!(
            "udp://h:5".parse::<RadioUri>().unwrap_err().kind,
            UriErrorKind::WrongScheme { expected: "radio" }
        );
    }

    #[test]
    fn canonical_display() {
        let show = |s: &str| s.parse::<LinkUri>().unwrap().to_string();
        assert_eq!(show("radio://0/80"), "radio://0/80/2M/E7E7E7E7E7");
        assert_eq!(show("radio://0/80/250K/1"), "radio://0/80/250K/0000000001");
        assert_eq!(
            show("radio://abc123/5/1m/0xff?rate_limit=100&safelink=0"),
            "radio://ABC123/5/1M/00000000FF?safelink=0&rate_limit=100"
        );
        assert_eq!(show("radio://0/5?safelink=1"), "radio://0/5/2M/E7E7E7E7E7");
    }

    fn arb_dongle() -> impl Strategy<Value = Dongle> {
        prop_oneof![
            any::<u16>().prop_map(Dongle::Index),
            "[A-Za-z0-9]{1,32}"
                .prop_filter_map("short numbers are indices", |s| { Dongle::serial(&s).ok() }),
        ]
    }

    fn arb_radio() -> impl Strategy<Value = RadioUri> {
        (
            arb_dongle(),
            0..=MAX_CHANNEL,
            prop_oneof![
                Just(DataRate::Rate250K),
                Just(DataRate::Rate1M),
                Just(DataRate::Rate2M)
            ],
            0u64..(1 << 40),
            any::<bool>(),
            proptest::option::of(1u32..),
        )
            .prop_map(|(d, c, r, a, s, l)| {
                RadioUri::new(d, c, r, Address::from_u64(a))
                    .unwrap()
                    .with_safelink(s)
                    .with_rate_limit(l.and_then(NonZeroU32::new))
            })
    }

    fn arb_udp() -> impl Strategy<Value = UdpUri> {
        let host = prop_oneof![
            any::<[u8; 4]>().prop_map(|o| Ipv4Addr::from(o).to_string()),
            any::<[u16; 8]>().prop_map(|s| Ipv6Addr::from(s).to_string()),
            "[a-zA-Z]([a-zA-Z0-9_-]{0,8}[a-zA-Z0-9])?(\\.[a-zA-Z]([a-zA-Z0-9-]{0,8}[a-zA-Z0-9])?){0,3}",
        ];
        (host, 1u16..).prop_map(|(h, p)| UdpUri::new(&h, p).unwrap())
    }

    fn arb_link() -> impl Strategy<Value = LinkUri> {
        prop_oneof![
            arb_radio().prop_map(LinkUri::Radio),
            arb_udp().prop_map(LinkUri::Udp)
        ]
    }

    proptest! {
        #[test]
        fn display_parses_back_to_the_same_value(u in arb_link()) {
            let shown = u.to_string();
            let back: LinkUri = shown.parse().map_err(|e| TestCaseError::fail(format!("{e}")))?;
            prop_assert_eq!(&back, &u);
            // The canonical form is a fixed point.
            prop_assert_eq!(back.to_string(), shown);
        }

        #[test]
        fn never_panics_on_any_string(s in any::<String>()) {
            let _ = s.parse::<LinkUri>();
        }

        #[test]
        fn never_panics_on_uri_like_strings(
            scheme in prop_oneof![
                Just("radio".to_string()),
                Just("udp".to_string()),
                Just("RADIO".to_string()),
                "[a-z]{0,5}",
            ],
            rest in "[0-9a-zA-Z/:?&=\\[\\].%_ -]{0,40}",
        ) {
            let s = format!("{scheme}://{rest}");
            if let Ok(u) = s.parse::<LinkUri>() {
                // Whatever parses prints to a form that parses to the same value.
                prop_assert_eq!(u.to_string().parse::<LinkUri>().ok(), Some(u));
            }
        }
    }
}
