"""``bus.tls`` and ``bus.access``: who may connect to the daemon's bus and what each may do.

Both map onto zenoh's own mechanisms (``amrd.security.zenoh_config`` writes the keys):
``bus.tls`` onto the TLS link (``transport/link/tls``: root CA, certificate and key, mutual TLS),
``bus.access`` onto zenoh's ``access_control`` with deny by default, one subject per role whose
members are certificate common names. Topics in roles are relative (``cmd/keyboard``,
``health/*``, ``**``), as everywhere else in amrd.
"""

from __future__ import annotations

from pydantic import field_validator, model_validator

from .base import Field, Section

# Topics only the daemon itself publishes: no role may be given "put" on them (a remote pose,
# path, map or transform would steer the robot as surely as a wheel command).
DAEMON_OWNED_TOPICS = ("pose", "path", "map", "tf/**", "scan", "odom", "amcl/**", "slam/**", "health/**",
                       "nav/**", "tracker/**", "costmap/**", "mcu/**", "sim/**", "cmd/vel/nav", "cmd/vel/arbitrated",
                       "cmd/vel/safe", "arbiter/**", "collision_monitor/**")


class TlsConfig(Section):
    root_ca_file: str = Field(..., min_length=1, description="PEM file of the CA that signed the daemon's and the clients' certificates")
    cert_file: str = Field(..., min_length=1, description="PEM certificate this side presents (the robot's, or a client's)")
    key_file: str = Field(..., min_length=1, description="PEM private key of cert_file (unencrypted, mode 0600)")
    mtls: bool = Field(True, description="mutual TLS: the daemon accepts only clients with a certificate signed by root_ca_file")
    verify_name_on_connect: bool = Field(True, description="a client checks that the daemon's certificate names the host it connects to")

    @model_validator(mode="after")
    def _files_are_usable(self) -> TlsConfig:
        from amrd.security.pki import check_tls_files

        problems = check_tls_files(self.root_ca_file, self.cert_file, self.key_file)
        if problems:
            raise ValueError("; ".join(problems))
        return self


class RoleConfig(Section):
    subscribe: list[str] = Field(default_factory=list, description="topics (wildcards allowed) whose messages the role receives")
    put: list[str] = Field(default_factory=list, description="topics the role may publish on")
    query: list[str] = Field(default_factory=list, description="queryables the role may ask (and get the reply of)")

    @model_validator(mode="after")
    def _topics_are_key_expressions(self) -> RoleConfig:
        import zenoh

        for action in ("subscribe", "put", "query"):
            for topic in getattr(self, action):
                if not topic or topic.startswith("/") or topic.endswith("/"):
                    raise ValueError(f"{action}: {topic!r} is not a relative topic such as 'cmd/keyboard' or 'health/*'")
                try:
                    zenoh.KeyExpr(f"x/{topic}")
                except Exception as exc:
                    raise ValueError(f"{action}: {topic!r} is not a zenoh key expression: {str(exc).split(' at /')[0]}") from None
        return self


def _default_roles() -> dict[str, RoleConfig]:
    watch = ["**"]
    read = ["status", "map", "map/list"]
    drive_q = ["goal", "cmd/stop", "amcl/initial_pose", "amcl/global_localization"]
    drive_p = ["cmd/keyboard", "cmd/vel/teleop"]
    return {
        "viewer": RoleConfig(subscribe=watch, query=read),
        "operator": RoleConfig(subscribe=watch, query=read + drive_q, put=drive_p),
        "admin": RoleConfig(subscribe=watch, query=read + drive_q + ["map/load", "map/save"], put=drive_p + ["cmd/wheels"]),
    }


class AccessConfig(Section):
    enabled: bool = Field(False, description="enforce the roles below on every remote session (zenoh access_control, deny by default)")
    roles: dict[str, RoleConfig] = Field(default_factory=_default_roles, description="role name -> what it may do; merged with the shipped viewer, operator, admin by name: a role given replaces that role, null removes it")
    clients: dict[str, str] = Field(default_factory=dict, description="certificate common name -> role (amrd certs issue writes the role into the certificate)")
    local_role: str | None = Field(None, description="role of sessions on the loopback interface (an SSH tunnel, amrctl on the robot); none: denied")

    @field_validator("roles", mode="before")
    @classmethod
    def _merge_with_shipped_roles(cls, value: object) -> object:
        # A config that adds a "maintenance" role keeps viewer/operator/admin; one that redefines
        # "operator" replaces only that one; "admin: null" removes a shipped role.
        if not isinstance(value, dict):
            return value
        merged: dict[object, object] = {name: role.model_dump() for name, role in _default_roles().items()}
        merged.update(value)
        return {name: role for name, role in merged.items() if role is not None}

    @model_validator(mode="after")
    def _roles_are_consistent(self) -> AccessConfig:
        import zenoh

        for cn, role in self.clients.items():
            if role not in self.roles:
                raise ValueError(f"clients.{cn}: role {role!r} is not defined; roles: {', '.join(sorted(self.roles))}")
        if self.local_role is not None and self.local_role not in self.roles:
            raise ValueError(f"local_role: role {self.local_role!r} is not defined; roles: {', '.join(sorted(self.roles))}")
        for name, rights in self.roles.items():
            for topic in rights.put:
                for owned in DAEMON_OWNED_TOPICS:
                    if zenoh.KeyExpr(f"x/{topic}").intersects(zenoh.KeyExpr(f"x/{owned}")):
                        raise ValueError(f"roles.{name}.put: {topic!r} covers {owned!r}, which only the daemon publishes")
        return self
