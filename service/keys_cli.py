"""``autoragdoll keys create|revoke|list|webhook``: manage API keys and tenants' webhooks.

Works on the store the environment selects (``AUTORAGDOLL_REDIS_URL``, else the embedded
SQLite in ``AUTORAGDOLL_DATA_DIR``), so run it with the same settings as the service.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import AccessStore, describe_key, new_key, open_access_store


def add_keys_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``keys`` and its subcommands on an argparse subparsers object."""
    p = subparsers.add_parser("keys", help="create, revoke and list API keys; tenant webhooks",
                              description=__doc__)
    p.add_argument("--data-dir", type=Path, help="data directory (AUTORAGDOLL_DATA_DIR)")
    sub = p.add_subparsers(dest="keys_command", required=True)
    c = sub.add_parser("create", help="create a key (printed once, stored hashed)")
    c.add_argument("--tenant", required=True, help="tenant the key's jobs belong to")
    c.add_argument("--admin", action="store_true", help="the key sees every tenant's jobs")
    c.add_argument("--label", default="", help="free text shown by `keys list`")
    c.set_defaults(func=_cmd_create)
    r = sub.add_parser("revoke", help="revoke a key by its id (takes effect within a second)")
    r.add_argument("key_id")
    r.set_defaults(func=_cmd_revoke)
    l_ = sub.add_parser("list", help="list keys (ids, tenants, roles; never the secrets)")
    l_.add_argument("--json", action="store_true", help="one JSON object per line")
    l_.set_defaults(func=_cmd_list)
    w = sub.add_parser("webhook", help="show a tenant's webhook secret; set or clear its URL")
    w.add_argument("--tenant", required=True)
    group = w.add_mutually_exclusive_group()
    group.add_argument("--url", help="call this URL for every job of the tenant")
    group.add_argument("--clear", action="store_true", help="remove the tenant's URL")
    w.set_defaults(func=_cmd_webhook)
    return p


def _access(args: argparse.Namespace) -> AccessStore:
    overrides = {"data_dir": args.data_dir} if args.data_dir else {}
    return open_access_store(Settings(**overrides))


def _cmd_create(args: argparse.Namespace) -> int:
    access = _access(args)
    plaintext, key = new_key(args.tenant, admin=args.admin, label=args.label)
    access.add_key(key)
    tenant = access.ensure_tenant(key.tenant)
    role = "admin key (sees every tenant)" if key.admin else "key"
    print(f"created {role} {key.id} for tenant {key.tenant!r}. It is shown only this once:\n")
    print(f"  {plaintext}\n")
    print("Send it as `Authorization: Bearer <key>`. Webhooks to this tenant are signed with "
          f"its secret:\n\n  {tenant.webhook_secret}")
    return 0


def _cmd_revoke(args: argparse.Namespace) -> int:
    key = _access(args).revoke_key(args.key_id, time.time())
    if key is None:
        raise ValueError(f"no key with id {args.key_id!r}")
    print(f"revoked key {key.id} of tenant {key.tenant!r}")
    return 0


def _when(stamp: float | None) -> str:
    return "-" if stamp is None else datetime.fromtimestamp(stamp, tz=UTC).strftime("%Y-%m-%d %H:%M")


def _cmd_list(args: argparse.Namespace) -> int:
    keys = _access(args).keys()
    if args.json:
        for key in keys:
            print(json.dumps(describe_key(key), sort_keys=True))
        return 0
    rows = [("id", "tenant", "role", "created", "revoked", "label")] + [
        (k.id, k.tenant, "admin" if k.admin else "tenant", _when(k.created_at),
         _when(k.revoked_at), k.label) for k in keys]
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:5], widths, strict=True)) + "  " + r[5])
    return 0


def _cmd_webhook(args: argparse.Namespace) -> int:
    from autoragdoll.service.webhooks import check_url

    access = _access(args)
    if args.url:
        check_url(args.url, allow_private=Settings().webhook_allow_private)
        tenant = access.set_webhook_url(args.tenant, args.url)
    elif args.clear:
        tenant = access.set_webhook_url(args.tenant, None)
    else:
        tenant = access.ensure_tenant(args.tenant)
    print(f"tenant {tenant.name!r}: webhook URL {tenant.webhook_url or '(none)'}")
    print(f"signing secret: {tenant.webhook_secret}")
    return 0
