"""Per-vehicle state of the live endpoints: an online matching trace per vehicle, bounded by
an LRU (at most ``max_vehicles``) and a TTL (``ttl_s`` since the last fix), optionally kept in
SQLite so that a restarted server picks the vehicles up again.

SQLite holds each vehicle's recent fixes (at most ``replay_fixes``), not the Rust lattice: a
vehicle is rebuilt on first use after a restart by replaying them through the online matcher,
which gives the same state whenever the replayed fixes cover the lattice window.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roadpred.online import OnlineMatcher, OnlineTrace

__all__ = ["Vehicle", "VehicleStore"]

Fix = tuple[float, float, float | None]


@dataclass
class Vehicle:
    """One live vehicle."""

    trace: OnlineTrace
    fixes: deque[Fix]
    last_seen: float
    lock: threading.Lock = field(default_factory=threading.Lock)


class VehicleStore:
    """Vehicles by id with LRU + TTL bounds (thread-safe)."""

    def __init__(
        self,
        matcher: OnlineMatcher,
        *,
        max_vehicles: int,
        ttl_s: float,
        sqlite_path: str | Path | None = None,
        replay_fixes: int = 64,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.matcher = matcher
        self.max_vehicles = max_vehicles
        self.ttl_s = ttl_s
        self.replay_fixes = replay_fixes
        self._clock = clock
        self._lock = threading.Lock()
        self._vehicles: OrderedDict[str, Vehicle] = OrderedDict()
        self._db: sqlite3.Connection | None = None
        if sqlite_path is not None:
            self._db = sqlite3.connect(str(sqlite_path), check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS vehicles "
                "(id TEXT PRIMARY KEY, last_seen REAL NOT NULL, fixes TEXT NOT NULL)"
            )
            self._db.commit()

    def _now(self) -> float:
        return float(self._clock())

    def __len__(self) -> int:
        return len(self._vehicles)

    def _expire(self, now: float) -> None:
        while self._vehicles:
            vid, v = next(iter(self._vehicles.items()))
            if now - v.last_seen <= self.ttl_s and len(self._vehicles) <= self.max_vehicles:
                break
            del self._vehicles[vid]

    def _restore(self, vid: str, now: float) -> Vehicle | None:
        if self._db is None:
            return None
        row = self._db.execute(
            "SELECT last_seen, fixes FROM vehicles WHERE id = ?", (vid,)
        ).fetchone()
        if row is None or now - row[0] > self.ttl_s:
            return None
        fixes: list[Fix] = [(f[0], f[1], f[2]) for f in json.loads(row[1])]
        v = self._new(row[0])
        self._feed(v, fixes)
        return v

    def _new(self, now: float) -> Vehicle:
        return Vehicle(self.matcher.trace(), deque(maxlen=self.replay_fixes), now)

    def _feed(self, v: Vehicle, fixes: list[Fix]) -> list[int]:
        lon = np.array([f[0] for f in fixes], np.float64)
        lat = np.array([f[1] for f in fixes], np.float64)
        timed = [f[2] is not None for f in fixes]
        t = np.array([f[2] for f in fixes], np.float64) if all(timed) and timed else None
        status = v.trace.push(lon, lat, t).tolist()
        v.fixes.extend(fixes)
        return status  # type: ignore[no-any-return,unused-ignore]

    def get(self, vid: str) -> Vehicle | None:
        """The vehicle, or None when unknown or expired."""
        now = self._now()
        with self._lock:
            self._expire(now)
            v = self._vehicles.get(vid)
            if v is None:
                v = self._restore(vid, now)
                if v is None:
                    return None
                self._vehicles[vid] = v
            self._vehicles.move_to_end(vid)
            return v

    def add_fixes(self, vid: str, fixes: list[Fix]) -> tuple[Vehicle, list[int]]:
        """Append fixes to a vehicle (created when new); the status code of each fix."""
        now = self._now()
        with self._lock:
            v = self._vehicles.get(vid) or self._restore(vid, now) or self._new(now)
            self._vehicles[vid] = v
            self._vehicles.move_to_end(vid)
            v.last_seen = now
            self._expire(now)
        with v.lock:
            status = self._feed(v, fixes)
            if self._db is not None:
                with self._lock:
                    self._db.execute(
                        "INSERT OR REPLACE INTO vehicles VALUES (?, ?, ?)",
                        (vid, now, json.dumps(list(v.fixes))),
                    )
                    self._db.execute(
                        "DELETE FROM vehicles WHERE last_seen < ?", (now - self.ttl_s,)
                    )
                    self._db.commit()
        return v, status

    def delete(self, vid: str) -> bool:
        with self._lock:
            found = self._vehicles.pop(vid, None) is not None
            if self._db is not None:
                cur = self._db.execute("DELETE FROM vehicles WHERE id = ?", (vid,))
                self._db.commit()
                found = found or cur.rowcount > 0
        return found

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
