//! Pose-source URIs, as written in configs and on the command line.
//!
//! | URI | meaning |
//! |---|---|
//! | `vrpn://host[:port][?trackers=a,b&frame=F]` | VRPN server over TCP only; port defaults to 3883; `trackers` keeps only those tracker names (default: all) |
//! | `natnet://host[:port][?local=ADDR&multicast=GROUP&data_port=N&frame=F]` | NatNet server; `port` is its command port (default 1510); `local` the local IPv4 address to use (and the interface to join multicast on); `multicast` forces multicast on `GROUP` (default: what the server's SERVERINFO says); `data_port` overrides the data port it announces |
//! | `replay://FILE[?speed=X&loop=1&frame=F]` | play a recording or a NatNet pcapng capture; `speed` (default 1, `0.01..=100`, [`crate::replay::SPEED_RANGE`]) scales time; `loop=1` repeats |
//! | `sim` | the simulated fleet's mocap (fed by the simulator) |
//!
//! `frame=F` is a [`FrameTransform`] name (`z-up`, `y-up`), default `z-up`. `host` is an IPv4
//! address, a bracketed IPv6 address or a host name. Errors name the URI and the bad part;
//! unknown options are errors that list the known ones.

use std::fmt;
use std::net::{IpAddr, Ipv4Addr};
use std::str::FromStr;

use streamline_core::FrameTransform;
use thiserror::Error;

use crate::{natnet, vrpn};

/// A parse error: the URI and what is wrong with which part.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{uri}: {part}: {reason}")]
pub struct UriError {
    /// the URI as given
    pub uri: String,
    /// the part at fault (`scheme`, `host`, `port`, `option local`, ...)
    pub part: String,
    /// what is wrong with it
    pub reason: String,
}

/// A VRPN source.
#[derive(Debug, Clone, PartialEq)]
pub struct VrpnUri {
    /// server host (address or name)
    pub host: String,
    /// TCP port
    pub port: u16,
    /// tracker names to keep; empty = all
    pub trackers: Vec<String>,
    /// frame conversion
    pub frame: FrameTransform,
}

/// A NatNet source.
#[derive(Debug, Clone, PartialEq)]
pub struct NatNetUri {
    /// server host (address or name)
    pub host: String,
    /// server command port
    pub port: u16,
    /// local address to bind and join multicast on
    pub local: Option<Ipv4Addr>,
    /// multicast group to force
    pub multicast: Option<Ipv4Addr>,
    /// data port overriding SERVERINFO's
    pub data_port: Option<u16>,
    /// frame conversion
    pub frame: FrameTransform,
}

/// A replay source.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayUri {
    /// file path, as written
    pub path: String,
    /// time scale (1 = as recorded)
    pub speed: f64,
    /// repeat forever
    pub repeat: bool,
    /// frame conversion (captures only)
    pub frame: FrameTransform,
}

/// Any pose source.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceUri {
    /// `vrpn://`
    Vrpn(VrpnUri),
    /// `natnet://`
    NatNet(NatNetUri),
    /// `replay://`
    Replay(ReplayUri),
    /// `sim`
    Sim,
}

struct Ctx<'a> {
    uri: &'a str,
}

impl Ctx<'_> {
    fn err(&self, part: impl Into<String>, reason: impl Into<String>) -> UriError {
        UriError {
            uri: self.uri.to_string(),
            part: part.into(),
            reason: reason.into(),
        }
    }

    fn options<'b>(
        &self,
        query: Option<&'b str>,
        known: &[&str],
    ) -> Result<Vec<(&'b str, &'b str)>, UriError> {
        let mut out: Vec<(&str, &str)> = Vec::new();
        for kv in query.unwrap_or("").split('&').filter(|s| !s.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| self.err(format!("option {kv}"), "expected key=value"))?;
            if !known.contains(&k) {
                return Err(self.err(
                    format!("option {k}"),
                    format!("unknown option (known: {})", known.join(", ")),
                ));
            }
            if out.iter().any(|(seen, _)| *seen == k) {
                return Err(self.err(format!("option {k}"), "given twice"));
            }
            out.push((k, v));
        }
        Ok(out)
    }

    fn frame(&self, v: &str) -> Result<FrameTransform, UriError> {
        v.parse()
            .map_err(|e: streamline_core::pose::UnknownTransform| {
                self.err("option frame", e.to_string())
            })
    }

    fn host_port(&self, authority: &str, default_port: u16) -> Result<(String, u16), UriError> {
        if authority.is_empty() {
            return Err(self.err("host", "missing"));
        }
        let (host, port) = if let Some(rest) = authority.strip_prefix('[') {
            let (h, after) = rest
                .split_once(']')
                .ok_or_else(|| self.err("host", "unclosed `[`"))?;
            h.parse::<std::net::Ipv6Addr>()
                .map_err(|_| self.err("host", format!("`{h}` is not an IPv6 address")))?;
            let port = match after {
                "" => None,
                p => Some(
                    p.strip_prefix(':')
                        .ok_or_else(|| self.err("host", format!("unexpected `{p}` after `]`")))?,
                ),
            };
            (h.to_string(), port)
        } else {
            match authority.split_once(':') {
                Some((h, p)) => (h.to_string(), Some(p)),
                None => (authority.to_string(), None),
            }
        };
        if host.is_empty() {
            return Err(self.err("host", "missing"));
        }
        if !authority.starts_with('[')
            && host.parse::<IpAddr>().is_err()
            && !host.split('.').all(|l| {
                !l.is_empty()
                    && l.chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
            })
        {
            return Err(self.err("host", format!("`{host}` is not an address or host name")));
        }
        let port = match port {
            None => default_port,
            Some(p) => match p.parse::<u16>() {
                Ok(n) if n > 0 => n,
                _ => return Err(self.err("port", format!("`{p}` is not a port in 1..=65535"))),
            },
        };
        Ok((host.to_ascii_lowercase(), port))
    }
}

fn ipv4(ctx: &Ctx<'_>, part: &str, v: &str) -> Result<Ipv4Addr, UriError> {
    v.parse().map_err(|_| {
        ctx.err(
            format!("option {part}"),
            format!("`{v}` is not an IPv4 address"),
        )
    })
}

impl FromStr for SourceUri {
    type Err = UriError;

    fn from_str(uri: &str) -> Result<SourceUri, UriError> {
        let ctx = Ctx { uri };
        let s = uri.trim();
        if s == "sim" || s == "sim://" {
            return Ok(SourceUri::Sim);
        }
        let (scheme, rest) = s
            .split_once("://")
            .ok_or_else(|| ctx.err("scheme", "expected vrpn://, natnet://, replay:// or sim"))?;
        let (body, query) = match rest.split_once('?') {
            Some((b, q)) => (b, Some(q)),
            None => (rest, None),
        };
        match scheme.to_ascii_lowercase().as_str() {
            "vrpn" => {
                let (host, port) = ctx.host_port(body.trim_end_matches('/'), vrpn::DEFAULT_PORT)?;
                let mut u = VrpnUri {
                    host,
                    port,
                    trackers: Vec::new(),
                    frame: FrameTransform::Identity,
                };
                for (k, v) in ctx.options(query, &["trackers", "frame"])? {
                    match k {
                        "trackers" => {
                            u.trackers = v
                                .split(',')
                                .filter(|t| !t.is_empty())
                                .map(str::to_string)
                                .collect()
                        }
                        _ => u.frame = ctx.frame(v)?,
                    }
                }
                Ok(SourceUri::Vrpn(u))
            }
            "natnet" => {
                let (host, port) =
                    ctx.host_port(body.trim_end_matches('/'), natnet::COMMAND_PORT)?;
                let mut u = NatNetUri {
                    host,
                    port,
                    local: None,
                    multicast: None,
                    data_port: None,
                    frame: FrameTransform::Identity,
                };
                for (k, v) in ctx.options(query, &["local", "multicast", "data_port", "frame"])? {
                    match k {
                        "local" => u.local = Some(ipv4(&ctx, k, v)?),
                        "multicast" => {
                            let g = ipv4(&ctx, k, v)?;
                            if !g.is_multicast() {
                                return Err(ctx.err(
                                    "option multicast",
                                    format!("{g} is not a multicast group (224.0.0.0/4)"),
                                ));
                            }
                            u.multicast = Some(g);
                        }
                        "data_port" => match v.parse::<u16>() {
                            Ok(p) if p > 0 => u.data_port = Some(p),
                            _ => {
                                return Err(ctx.err(
                                    "option data_port",
                                    format!("`{v}` is not a port in 1..=65535"),
                                ));
                            }
                        },
                        _ => u.frame = ctx.frame(v)?,
                    }
                }
                Ok(SourceUri::NatNet(u))
            }
            "replay" => {
                if body.is_empty() {
                    return Err(ctx.err("file", "missing"));
                }
                let mut u = ReplayUri {
                    path: body.to_string(),
                    speed: 1.0,
                    repeat: false,
                    frame: FrameTransform::Identity,
                };
                for (k, v) in ctx.options(query, &["speed", "loop", "frame"])? {
                    match k {
                        "speed" => match v.parse::<f64>() {
                            Ok(x) if crate::replay::SPEED_RANGE.contains(&x) => u.speed = x,
                            _ => {
                                let r = crate::replay::SPEED_RANGE;
                                return Err(ctx.err(
                                    "option speed",
                                    format!(
                                        "`{v}` is not a speed in {}..={} (times as fast as recorded)",
                                        r.start(),
                                        r.end()
                                    ),
                                ));
                            }
                        },
                        "loop" => {
                            u.repeat = match v {
                                "1" | "true" => true,
                                "0" | "false" => false,
                                _ => {
                                    return Err(
                                        ctx.err("option loop", format!("`{v}` is not 0 or 1"))
                                    );
                                }
                            }
                        }
                        _ => u.frame = ctx.frame(v)?,
                    }
                }
                Ok(SourceUri::Replay(u))
            }
            other => Err(ctx.err(
                "scheme",
                format!("unknown scheme `{other}` (known: vrpn, natnet, replay, sim)"),
            )),
        }
    }
}

fn host(h: &str) -> String {
    if h.contains(':') {
        format!("[{h}]")
    } else {
        h.to_string()
    }
}

impl fmt::Display for SourceUri {
    /// The canonical form: explicit port, options only when not default.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut opts: Vec<String> = Vec::new();
        let frame = |t: FrameTransform, o: &mut Vec<String>| {
            if t != FrameTransform::Identity {
                o.push(format!("frame={t}"));
            }
        };
        match self {
            SourceUri::Sim => return f.write_str("sim"),
            SourceUri::Vrpn(u) => {
                write!(f, "vrpn://{}:{}", host(&u.host), u.port)?;
                if !u.trackers.is_empty() {
                    opts.push(format!("trackers={}", u.trackers.join(",")));
                }
                frame(u.frame, &mut opts);
            }
            SourceUri::NatNet(u) => {
                write!(f, "natnet://{}:{}", host(&u.host), u.port)?;
                if let Some(l) = u.local {
                    opts.push(format!("local={l}"));
                }
                if let Some(g) = u.multicast {
                    opts.push(format!("multicast={g}"));
                }
                if let Some(p) = u.data_port {
                    opts.push(format!("data_port={p}"));
                }
                frame(u.frame, &mut opts);
            }
            SourceUri::Replay(u) => {
                write!(f, "replay://{}", u.path)?;
                if u.speed != 1.0 {
                    opts.push(format!("speed={}", u.speed));
                }
                if u.repeat {
                    opts.push("loop=1".into());
                }
                frame(u.frame, &mut opts);
            }
        }
        if !opts.is_empty() {
            write!(f, "?{}", opts.join("&"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> SourceUri {
        s.parse().unwrap_or_else(|e| panic!("{s}: {e}"))
    }

    fn err(s: &str) -> String {
        s.parse::<SourceUri>().unwrap_err().to_string()
    }

    #[test]
    fn defaults_and_canonical_form() {
        assert_eq!(parse("vrpn://10.0.0.5").to_string(), "vrpn://10.0.0.5:3883");
        assert_eq!(
            parse("vrpn://Vicon-PC:801/").to_string(),
            "vrpn://vicon-pc:801"
        );
        assert_eq!(parse("natnet://[::1]").to_string(), "natnet://[::1]:1510");
        assert_eq!(parse("sim"), SourceUri::Sim);
        for s in [
            "vrpn://h:1?trackers=cf1,cf2&frame=y-up",
            "natnet://127.0.0.1:5000?local=127.0.0.1&multicast=239.255.42.99&data_port=6000",
            "replay://rec/a b.slm?speed=2&loop=1",
        ] {
            let u = parse(s);
            assert_eq!(parse(&u.to_string()), u, "{s}");
        }
        let SourceUri::NatNet(n) = parse("natnet://motive?local=10.1.1.2&multicast=239.255.42.99")
        else {
            panic!()
        };
        assert_eq!(
            (n.port, n.local, n.multicast),
            (
                1510,
                Some(Ipv4Addr::new(10, 1, 1, 2)),
                Some(natnet::DEFAULT_MULTICAST_GROUP)
            )
        );
        let SourceUri::Replay(r) = parse("replay:///tmp/x.pcapng") else {
            panic!()
        };
        assert_eq!(r.path, "/tmp/x.pcapng");
    }

    proptest::proptest! {
        #[test]
        fn never_panics_and_canonical_forms_reparse(s in "(vrpn|natnet|replay|sim|x)?(://)?[a-z0-9.:\\[\\]?=&,/_-]{0,40}") {
            if let Ok(u) = s.parse::<SourceUri>() {
                proptest::prop_assert_eq!(u.to_string().parse::<SourceUri>(), Ok(u));
            }
        }
    }

    #[test]
    fn errors_name_the_bad_part() {
        assert_eq!(
            err("vrpn://h:0"),
            "vrpn://h:0: port: `0` is not a port in 1..=65535"
        );
        assert_eq!(
            err("vrpn://h:99999"),
            "vrpn://h:99999: port: `99999` is not a port in 1..=65535"
        );
        assert!(
            err("natnet://h?multicast=10.0.0.1")
                .contains("option multicast: 10.0.0.1 is not a multicast group")
        );
        assert!(err("natnet://h?local=abc").contains("option local: `abc` is not an IPv4 address"));
        assert!(
            err("natnet://h?lokal=1.2.3.4").contains(
                "option lokal: unknown option (known: local, multicast, data_port, frame)"
            )
        );
        assert!(err("ftp://h").contains("scheme: unknown scheme `ftp`"));
        assert!(err("localhost:3883").contains("scheme"));
        assert!(err("vrpn://").contains("host: missing"));
        assert!(err("vrpn://bad host").contains("host: `bad host`"));
        assert!(err("replay://").contains("file: missing"));
        assert!(err("replay://f?speed=-1").contains("option speed"));
        // Issue 10 item 8: 1e-308 overflowed the frame times (a panic, exit 0), 10000 with
        // loop=1 spun without yielding; both are outside the range now.
        for bad in ["1e-308", "10000", "0", "NaN", "inf", "x"] {
            assert_eq!(
                err(&format!("replay://f?speed={bad}")),
                format!(
                    "replay://f?speed={bad}: option speed: `{bad}` is not a speed in 0.01..=100 \
                     (times as fast as recorded)"
                )
            );
        }
        for ok in ["0.01", "100", "2.5"] {
            let SourceUri::Replay(r) = parse(&format!("replay://f?speed={ok}")) else {
                panic!()
            };
            assert_eq!(r.speed, ok.parse::<f64>().unwrap());
        }
        assert!(
            err("vrpn://h?frame=x-up").contains("option frame: unknown frame transform `x-up`")
        );
        assert!(err("vrpn://h?frame=y-up&frame=z-up").contains("given twice"));
        assert!(err("natnet://[::1").contains("unclosed"));
    }
}
