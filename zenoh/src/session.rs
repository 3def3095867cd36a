//! A `zenoh::Config` from `[zenoh]`, so the bridge and its clients join the
//! network the same careful way: the mode given, only the endpoints given,
//! multicast scouting off unless enabled, and a peer listening on loopback
//! unless told otherwise (never Zenoh's own default of every interface).

use crate::config::{ZenohConfig, ZenohMode, check_endpoint};

use crate::ZenohError;

/// Where and how to join.
#[derive(Debug, Clone, PartialEq)]
pub struct Network {
    /// Peer or client.
    pub mode: ZenohMode,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Endpoints to listen on (none for a client).
    pub listen: Vec<String>,
    /// Multicast scouting.
    pub multicast_scouting: bool,
}

impl Network {
    /// The bridge's network from its configuration (defaults applied).
    pub fn from_config(z: &ZenohConfig) -> Self {
        Network {
            mode: z.mode,
            connect: z.connect.clone(),
            listen: z.listen_endpoints(),
            multicast_scouting: z.multicast_scouting,
        }
    }

    /// A client tool's network (`monitor`, `remote`): a peer that connects
    /// to `connect` and listens nowhere, so it opens no port of its own.
    pub fn connecting(connect: Vec<String>) -> Self {
        Network {
            mode: ZenohMode::Peer,
            connect,
            listen: Vec::new(),
            multicast_scouting: false,
        }
    }

    /// The Zenoh configuration.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ZenohError> {
        for ep in self.connect.iter().chain(&self.listen) {
            check_endpoint(ep).map_err(ZenohError::Usage)?;
        }
        let mut c = zenoh::Config::default();
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| ZenohError::zenoh(&format!("setting {key} = {value}"), e))
        };
        let mode = match self.mode {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        };
        set(&mut c, "mode", format!("\"{mode}\""))?;
        set(&mut c, "connect/endpoints", list(&self.connect))?;
        set(&mut c, "listen/endpoints", list(&self.listen))?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        // Gossip would teach peers each other's addresses behind our back;
        // with explicit endpoints there is nothing to gossip about.
        set(
            &mut c,
            "scouting/gossip/enabled",
            self.multicast_scouting.to_string(),
        )?;
        // Only the topics: no admin space for remote queries.
        set(&mut c, "adminspace/enabled", "false".into())?;
        Ok(c)
    }

    /// Opens a session.
    pub fn open(&self) -> Result<zenoh::Session, ZenohError> {
        use zenoh::Wait;
        let c = self.zenoh_config()?;
        zenoh::open(c)
            .wait()
            .map_err(|e| ZenohError::zenoh("opening the session", e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_listen_on_loopback_only_and_do_not_scout() {
        let net = Network::from_config(&ZenohConfig::default());
        assert_eq!(net.listen, vec!["tcp/127.0.0.1:7447"]);
        assert!(!net.multicast_scouting);
        let c = net.zenoh_config().unwrap();
        let listen = c.get_json("listen/endpoints").unwrap();
        assert!(listen.contains("127.0.0.1:7447"), "{listen}");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let client = Network::connecting(vec!["tcp/10.0.0.5:7447".into()]);
        assert_eq!(
            client
                .zenoh_config()
                .unwrap()
                .get_json("listen/endpoints")
                .unwrap(),
            "[]"
        );
        let bad = Network::connecting(vec!["udp/1.2.3.4:1".into()]);
        assert!(matches!(bad.zenoh_config(), Err(ZenohError::Usage(_))));
    }
}
