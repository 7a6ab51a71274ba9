"""``bus.tls`` and ``bus.access`` as zenoh configuration (``transport/link/tls``, ``access_control``).

Zenoh facts this mapping relies on (zenoh 1.10, checked by tests/test_sec_tls.py on loopback):

* TLS keys: ``root_ca_certificate``, ``listen_certificate``/``listen_private_key`` (the side
  that accepts), ``connect_certificate``/``connect_private_key`` (the side that dials),
  ``enable_mtls``. A client presents its certificate only when ``enable_mtls`` is true on its
  side as well; a client without one is refused in the TLS handshake ("CertificateRequired").
* Access control runs in the daemon's session on messages from and to remote sessions only
  (the daemon's own services are never filtered). ``ingress`` is what a remote sends us,
  ``egress`` what we send it. Subjects match by ``cert_common_names`` or ``interfaces``.
* A remote publisher sends a stream of puts only while it knows a matching subscriber: the
  daemon's ``declare_subscriber`` must be allowed *egress* on what a role may put, or only the
  first put arrives. Likewise ``declare_queryable`` for what it may query.
"""

from __future__ import annotations

import os
from typing import Any

from amrd.config.security import AccessConfig, RoleConfig, TlsConfig


def tls_settings(tls: TlsConfig, *, listens: bool) -> dict[str, Any]:
    """The ``transport/link/tls`` object; ``listens``: the side that accepts connections."""
    ca, cert, key = (os.path.abspath(p) for p in (tls.root_ca_file, tls.cert_file, tls.key_file))
    out: dict[str, Any] = {"root_ca_certificate": ca, "enable_mtls": bool(tls.mtls),
                           "connect_certificate": cert, "connect_private_key": key,
                           "verify_name_on_connect": bool(tls.verify_name_on_connect)}
    if listens:
        out.update({"listen_certificate": cert, "listen_private_key": key})
    return out


def _rules_for(role_name: str, role: RoleConfig, prefix: str) -> list[dict[str, Any]]:
    def keys(topics: list[str]) -> list[str]:
        return [f"{prefix}/{t}" for t in topics]

    rules = []

    def add(what: str, messages: list[str], flow: str, topics: list[str]) -> None:
        if topics:
            rules.append({"id": f"{role_name}/{what}", "messages": messages, "flows": [flow],
                          "permission": "allow", "key_exprs": keys(topics)})

    add("subscribe", ["declare_subscriber"], "ingress", role.subscribe)
    add("receive", ["put", "delete"], "egress", role.subscribe)
    add("put", ["put"], "ingress", role.put)
    add("put-routes", ["declare_subscriber"], "egress", role.put)
    add("query", ["query"], "ingress", role.query)
    add("reply", ["reply"], "egress", role.query)
    add("query-routes", ["declare_queryable"], "egress", role.query)
    if role.subscribe:
        # discovery (amrctl topics): the daemon's liveliness tokens under <prefix>/@pub and @srv
        # (verbatim chunks: a '**' never covers them); a client's own tokens stay refused, so no
        # one can pose as a publisher of the daemon's topics.
        tokens = [f"{prefix}/@pub/**", f"{prefix}/@srv/**"]
        rules.append({"id": f"{role_name}/discover", "messages": ["liveliness_query", "declare_liveliness_subscriber"],
                      "flows": ["ingress"], "permission": "allow", "key_exprs": tokens})
        rules.append({"id": f"{role_name}/discover-replies", "messages": ["reply", "liveliness_token"],
                      "flows": ["egress"], "permission": "allow", "key_exprs": tokens})
    return rules


def access_control(access: AccessConfig, prefix: str) -> dict[str, Any]:
    """The ``access_control`` object: deny by default, one policy per role in use.

    ``prefix`` is ``<key_prefix>/<robot_id>``; role topics are relative to it.
    """
    if not access.enabled:
        return {"enabled": False}
    members: dict[str, list[str]] = {}
    for cn, role in sorted(access.clients.items()):
        members.setdefault(role, []).append(cn)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    used = set(members) | ({access.local_role} if access.local_role else set())
    for name in sorted(used):
        role_rules = _rules_for(name, access.roles[name], prefix)
        if not role_rules:
            continue
        rules += role_rules
        subject_ids = []
        if name in members:
            subjects.append({"id": f"role:{name}", "cert_common_names": members[name]})
            subject_ids.append(f"role:{name}")
        if access.local_role == name:
            subjects.append({"id": "loopback", "interfaces": ["lo"]})
            subject_ids.append("loopback")
        policies.append({"id": f"policy:{name}", "rules": [r["id"] for r in role_rules], "subjects": subject_ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
