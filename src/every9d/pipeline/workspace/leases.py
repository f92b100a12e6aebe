"""Leases of the browser tools: one page per item, renewed by its heartbeat, ended when it expires."""

from __future__ import annotations

import time
from collections.abc import Iterable

from every9d.errors import InputError
from every9d.pipeline.workspace.store import Store
from every9d.pipeline.workspace.stored import LEASE_TOOLS, Lease, LeaseTool


class Leases(Store):
    """Leases of the browser tools: one page per item, renewed by its heartbeat, ended when it expires."""

    # what makes an item of a tool's queue done (it is then neither leased nor kept leased)
    _LEASE_DONE = {
        "verify": "SELECT 1 FROM decisions WHERE iteration = ?1 AND video_id = ?2",
        "annotate": "SELECT 1 FROM reference_annotations WHERE iteration = ?1 AND video_id = ?2 "
        "UNION ALL SELECT 1 FROM decisions WHERE iteration = ?1 AND video_id = ?2",
        "review": "SELECT 1 FROM annotation_reviews WHERE iteration = ?1 AND video_id = ?2",
    }

    @staticmethod
    def _check_tool(tool: LeaseTool) -> None:
        if tool not in LEASE_TOOLS:
            raise InputError(f"lease: tool must be one of {', '.join(LEASE_TOOLS)}, got {tool!r}")

    def _lease_done(self, tool: LeaseTool, iteration: int, video_id: str) -> bool:
        return self._one(self._LEASE_DONE[tool], (iteration, video_id)) is not None

    def acquire_leases(
        self,
        tool: LeaseTool,
        iteration: int,
        candidates: Iterable[str],
        holder: str,
        who: str,
        want: int,
        ttl_s: float,
        at: float | None = None,
    ) -> list[str]:
        """Lease items of a tool's queue to one page, in one transaction: expired leases end, the page's
        own leases are renewed (those whose item is done meanwhile end), and free items that are not done
        are added from `candidates` (in its order) until the page holds `want`. Returns the page's leased
        video ids in the order of `candidates` (an own lease on an item no longer a candidate ends)."""
        self._check_tool(tool)
        t = time.time() if at is None else float(at)
        order = {v: i for i, v in enumerate(candidates)}
        with self.transaction():
            self._write("DELETE FROM leases WHERE expires_at <= ?", (t,))
            held = [
                r[0]
                for r in self._rows(
                    "SELECT video_id FROM leases WHERE tool = ? AND iteration = ? AND holder = ?",
                    (tool, iteration, holder),
                )
            ]
            keep = [v for v in held if v in order and not self._lease_done(tool, iteration, v)]
            for v in set(held) - set(keep):
                self._write(
                    "DELETE FROM leases WHERE tool = ? AND iteration = ? AND video_id = ?", (tool, iteration, v)
                )
            self._write(
                "UPDATE leases SET expires_at = ?, who = ? WHERE tool = ? AND iteration = ? AND holder = ?",
                (t + ttl_s, who, tool, iteration, holder),
            )
            taken = {
                r[0]
                for r in self._rows("SELECT video_id FROM leases WHERE tool = ? AND iteration = ?", (tool, iteration))
            }
            for v in order:
                if len(keep) >= want:
                    break
                if v in taken or self._lease_done(tool, iteration, v):
                    continue
                self._write(
                    "INSERT INTO leases(tool, iteration, video_id, holder, who, expires_at) VALUES (?, ?, ?, ?, ?, ?)",
                    (tool, iteration, v, holder, who, t + ttl_s),
                )
                keep.append(v)
        return sorted(keep, key=order.__getitem__)

    def take_lease(
        self,
        tool: LeaseTool,
        iteration: int,
        video_id: str,
        holder: str,
        who: str,
        ttl_s: float,
        at: float | None = None,
    ) -> Lease | None:
        """Lease one given item to a page if nobody else holds it (the page's own lease is renewed);
        returns the lease, or the other page's lease that prevents it (check `.holder`)."""
        self._check_tool(tool)
        t = time.time() if at is None else float(at)
        with self.transaction():
            self._write("DELETE FROM leases WHERE expires_at <= ?", (t,))
            other = self.lease_of(tool, iteration, video_id, at=t)
            if other is not None and other.holder != holder:
                return other
            self._write(
                "INSERT INTO leases(tool, iteration, video_id, holder, who, expires_at) VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(tool, iteration, video_id) DO UPDATE SET expires_at = excluded.expires_at, who = excluded.who",
                (tool, iteration, video_id, holder, who, t + ttl_s),
            )
        return Lease(tool, iteration, video_id, holder, who, t + ttl_s)  # type: ignore[arg-type]

    def renew_leases(self, holder: str, ttl_s: float, at: float | None = None) -> int:
        """Extend every lease of a page (its heartbeat); returns how many it holds."""
        t = time.time() if at is None else float(at)
        with self.transaction():
            return self._write(
                "UPDATE leases SET expires_at = ? WHERE holder = ? AND expires_at > ?", (t + ttl_s, holder, t)
            ).rowcount

    def release_leases(self, holder: str, tool: LeaseTool | None = None, video_id: str | None = None) -> int:
        """End a page's leases (all, one tool's, or one item's); returns how many ended."""
        sql, params = "DELETE FROM leases WHERE holder = ?", [holder]
        if tool is not None:
            sql, params = sql + " AND tool = ?", params + [tool]
        if video_id is not None:
            sql, params = sql + " AND video_id = ?", params + [video_id]
        with self.transaction():
            return self._write(sql, tuple(params)).rowcount

    def lease_of(self, tool: LeaseTool, iteration: int, video_id: str, at: float | None = None) -> Lease | None:
        """The active lease of an item, or None."""
        t = time.time() if at is None else float(at)
        r = self._one(
            "SELECT tool, iteration, video_id, holder, who, expires_at FROM leases "
            "WHERE tool = ? AND iteration = ? AND video_id = ? AND expires_at > ?",
            (tool, iteration, video_id, t),
        )
        return None if r is None else Lease(*r)

    def leases(self, tool: LeaseTool | None = None, at: float | None = None) -> list[Lease]:
        """Active leases (of one tool, or all), by tool, iteration and video id."""
        t = time.time() if at is None else float(at)
        where, params = ("AND tool = ?", (t, tool)) if tool is not None else ("", (t,))
        rows = self._rows(
            f"SELECT tool, iteration, video_id, holder, who, expires_at FROM leases WHERE expires_at > ? {where} "
            "ORDER BY tool, iteration, video_id",
            params,
        )
        return [Lease(*r) for r in rows]
