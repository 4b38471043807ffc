//! Who may do what: the roles of a command socket peer, from the kernel's word on its
//! identity (`SO_PEERCRED`: uid, gid; `SO_PEERGROUPS`: supplementary groups), mapped through
//! the `[roles]` config to Unix groups. Nothing a command says about its sender counts.
//!
//! | role | held by | may |
//! |---|---|---|
//! | anyone | every peer that could connect | `stop` |
//! | read | `roles.read` groups, root, exod's own user, and every holder of another role | `watch` (state, events), `get_gains` |
//! | operator | `roles.operator` groups | enable, disable, start/stop trajectory, reset fault |
//! | engineer | `roles.engineer` groups | set gains, set controller, save gains |
//! | supervisor | `roles.supervisor` groups | its `stop` is a protective stop (latched) |
//!
//! Root is not special beyond reading: `sudo exoctl enable` needs root in an operator group.

use crate::config::RolesConfig;
use exo_ipc_types::control::Peer;
use exo_ipc_types::{CommandKind, Role};

/// One role's groups: their names (for messages) and the gids that exist.
#[derive(Debug, Clone, Default)]
struct Groups {
    names: Vec<String>,
    gids: Vec<u32>,
}

impl Groups {
    fn holds(&self, peer: &Peer) -> bool {
        self.gids.iter().any(|&g| peer.in_group(g))
    }
}

/// The roles of the `[roles]` config, resolved to gids at start-up.
#[derive(Debug, Clone)]
pub struct Roles {
    read: Groups,
    operator: Groups,
    engineer: Groups,
    supervisor: Groups,
    exod_uid: u32,
}

/// The gid of group `name`, if it exists (the group database: /etc/group, NSS).
pub fn group_id(name: &str) -> Option<u32> {
    nix::unistd::Group::from_name(name).ok().flatten().map(|g| g.gid.as_raw())
}

impl Roles {
    /// Resolves the group names of `cfg` with `lookup` (normally [`group_id`]); exod runs as
    /// `exod_uid`. Returns the roles and one warning per group that does not exist (its role
    /// then has fewer holders, possibly none).
    pub fn resolve(cfg: &RolesConfig, exod_uid: u32, lookup: impl Fn(&str) -> Option<u32>) -> (Roles, Vec<String>) {
        let mut warnings = Vec::new();
        let mut groups = |role: &str, names: &[String]| {
            let mut gids = Vec::new();
            for n in names {
                match lookup(n) {
                    Some(g) => gids.push(g),
                    None => warnings.push(format!("roles.{role}: group {n:?} does not exist; no one holds it")),
                }
            }
            Groups { names: names.to_vec(), gids }
        };
        let roles = Roles {
            read: groups("read", &cfg.read),
            operator: groups("operator", &cfg.operator),
            engineer: groups("engineer", &cfg.engineer),
            supervisor: groups("supervisor", &cfg.supervisor),
            exod_uid,
        };
        (roles, warnings)
    }

    fn groups(&self, role: Role) -> Option<&Groups> {
        match role {
            Role::Read => Some(&self.read),
            Role::Operator => Some(&self.operator),
            Role::Engineer => Some(&self.engineer),
            Role::Supervisor => Some(&self.supervisor),
            Role::Exod | Role::Anyone => None,
        }
    }

    /// Whether `peer` holds `role`.
    pub fn holds(&self, peer: &Peer, role: Role) -> bool {
        match role {
            Role::Exod => false,
            Role::Anyone => true,
            Role::Read => {
                peer.uid == 0
                    || peer.uid == self.exod_uid
                    || self.read.holds(peer)
                    || [Role::Operator, Role::Engineer, Role::Supervisor].into_iter().any(|r| self.holds(peer, r))
            }
            r => self.groups(r).is_some_and(|g| g.holds(peer)),
        }
    }

    /// The roles `peer` holds, for messages ("read, operator").
    pub fn held(&self, peer: &Peer) -> String {
        let held: Vec<&str> = [Role::Read, Role::Operator, Role::Engineer, Role::Supervisor]
            .into_iter()
            .filter(|&r| self.holds(peer, r))
            .map(Role::name)
            .collect();
        if held.is_empty() {
            "none".to_owned()
        } else {
            held.join(", ")
        }
    }

    /// Whether `peer` may send `kind`: `Ok(role)` is the role it is accepted under (recorded in
    /// its events; a supervisor's `stop` is a protective stop), `Err(text)` names the role
    /// needed, its groups and what the peer holds.
    pub fn authorize(&self, peer: &Peer, kind: CommandKind) -> Result<Role, String> {
        let needed = kind.required_role();
        if needed == Role::Anyone {
            return Ok(if self.holds(peer, Role::Supervisor) { Role::Supervisor } else { Role::Anyone });
        }
        if self.holds(peer, needed) {
            return Ok(needed);
        }
        let groups = self.groups(needed).map(|g| g.names.join(", ")).unwrap_or_default();
        Err(format!(
            "{} needs role {} (group {groups}); uid {} holds: {}",
            kind.name(),
            needed.name(),
            peer.uid,
            self.held(peer)
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXO: u32 = 900;
    const OPERATOR: u32 = 901;
    const ENGINEER: u32 = 902;
    const SUPERVISOR: u32 = 903;

    fn roles() -> Roles {
        let lookup = |n: &str| match n {
            "exo" => Some(EXO),
            "exo-operator" => Some(OPERATOR),
            "exo-engineer" => Some(ENGINEER),
            "exo-supervisor" => Some(SUPERVISOR),
            _ => None,
        };
        let (r, warnings) = Roles::resolve(&RolesConfig::default(), 999, lookup);
        assert!(warnings.is_empty(), "{warnings:?}");
        r
    }

    fn peer(uid: u32, gid: u32, groups: &[u32]) -> Peer {
        Peer { pid: 1, uid, gid, groups: groups.to_vec() }
    }

    #[test]
    fn every_command_needs_its_role_and_stop_needs_none() {
        let r = roles();
        let reader = peer(1000, 1000, &[EXO]);
        let operator = peer(1001, 1001, &[EXO, OPERATOR]);
        let engineer = peer(1002, ENGINEER, &[]); // the primary group counts too
        let stranger = peer(1003, 1003, &[]);
        assert_eq!(r.authorize(&reader, CommandKind::Watch), Ok(Role::Read));
        assert_eq!(r.authorize(&reader, CommandKind::GetGains), Ok(Role::Read), "reading gains is reading");
        assert!(r.authorize(&stranger, CommandKind::GetGains).is_err());
        assert_eq!(r.authorize(&operator, CommandKind::Enable), Ok(Role::Operator));
        assert_eq!(r.authorize(&operator, CommandKind::ResetFault), Ok(Role::Operator));
        assert_eq!(r.authorize(&engineer, CommandKind::SetGains), Ok(Role::Engineer));
        assert_eq!(r.authorize(&engineer, CommandKind::Watch), Ok(Role::Read), "a role holder may read");
        let e = r.authorize(&reader, CommandKind::Enable).unwrap_err();
        assert!(e.contains("needs role operator") && e.contains("exo-operator") && e.contains("holds: read"), "{e}");
        assert!(e.len() <= exo_ipc_types::REPLY_REASON_LEN, "{} bytes: {e}", e.len());
        let e = r.authorize(&operator, CommandKind::SetGains).unwrap_err();
        assert!(e.contains("needs role engineer"), "{e}");
        assert!(r.authorize(&stranger, CommandKind::Watch).is_err());
        for p in [&reader, &operator, &engineer, &stranger] {
            assert_eq!(r.authorize(p, CommandKind::Stop), Ok(Role::Anyone), "stop is always allowed");
        }
    }

    #[test]
    fn the_supervisors_stop_is_recognised_by_its_group_not_its_words() {
        let r = roles();
        let supervisor = peer(999, 999, &[SUPERVISOR]);
        assert_eq!(r.authorize(&supervisor, CommandKind::Stop), Ok(Role::Supervisor));
        assert!(r.authorize(&supervisor, CommandKind::Enable).is_err(), "protective stop only");
        assert!(r.authorize(&supervisor, CommandKind::SetGains).is_err());
    }

    #[test]
    fn root_and_exods_user_may_read_but_nothing_more() {
        let r = roles();
        for p in [peer(0, 0, &[]), peer(999, 999, &[])] {
            assert_eq!(r.authorize(&p, CommandKind::Watch), Ok(Role::Read));
            assert_eq!(r.authorize(&p, CommandKind::GetGains), Ok(Role::Read), "exo-foxglove's parameters");
            assert!(r.authorize(&p, CommandKind::Enable).is_err());
            assert_eq!(r.authorize(&p, CommandKind::Stop), Ok(Role::Anyone));
        }
    }

    #[test]
    fn a_missing_group_is_reported_and_grants_nothing() {
        let (r, warnings) = Roles::resolve(&RolesConfig::default(), 999, |n| (n == "exo").then_some(EXO));
        assert_eq!(warnings.len(), 3, "{warnings:?}");
        assert!(warnings[0].contains("roles.operator") && warnings[0].contains("exo-operator"), "{warnings:?}");
        assert!(r.authorize(&peer(5, 5, &[EXO, OPERATOR]), CommandKind::Enable).is_err());
    }
}
