"""Every module its own Ray actor (``--backend ray --ray-actors modules``).

``ray_backend.run_on_ray`` runs a whole run in one actor, on the virtual-time loop. Here each
module is an async Ray actor hosting one :class:`~ca_env.runtime.module.Module`, unchanged: the
module reaches everything through its ``rt``, and in an actor that ``rt`` is a
:class:`ModuleRuntime`, which stands in for the in-process ``Runtime``:

* ``rt.loop`` is a :class:`RealTimeLoop`: ``call_later`` is an asyncio timer (one unit of
  virtual time is ``time_unit`` seconds), ``now`` is wall-clock time in those units, and
  ``send`` is a fire-and-forget Ray call to the receiving module's actor, counted as ``hops``
  messages (a relayed reply is one call; the sense flood is relayed hop by hop, one call per
  hop, so ``RunConfig.flood`` must be ``"hops"``: the collapsed flood reads the lattice).
  There is no sampled delay: the delays are those of Ray and the machine.
* ``rt.physics`` is a :class:`Hardware`: what a real module's hardware gives it -- its own
  sensing and face connectors and the encoder reading of its own place, held in a register that
  the physics actor writes (a fire-and-forget call to every module whose sensing a move
  changed), so a read never waits on another actor and the mailbox keeps flowing; actuation
  (``move``, also of a neighbour it pivots: one blocking call, the answer is whether it moved)
  and its own state register (fire-and-forget).
* ``rt.record`` / ``rt.turn_done`` report to the physics actor; the sleep between turns is an
  asyncio timer in the module's own actor.

The physics actor (:class:`PhysicsHost`) holds a ``runner.Runtime``: its ``Physics`` is the one
arbiter of moves, and its bookkeeping (turns, rounds, splits, rule counts) is the in-process
code. The run ends when it has counted ``rounds`` rounds; from then on it refuses moves, so the
result is the world at that moment.

Not reproducible per seed: the order of events is whatever the processes make of it.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
import traceback
from collections.abc import Callable
from typing import Any

import ray

from ca_env.rulelang import RuleSet, load_rules
from ca_env.runtime.module import Module
from ca_env.runtime.physics import FACES, MOORE
from ca_env.runtime.runner import DEFAULT_TIME_UNIT, STAT_KEYS, RunConfig, Runtime, rule_view


def check_config(cfg: RunConfig) -> None:
    """Refuse what cannot run with every module a separate actor."""
    if cfg.flood != "hops":
        raise ValueError(
            "modules as Ray actors need flood='hops' (--flood hops): the collapsed flood reads "
            "the lattice centrally"
        )
    if cfg.schedule != "async":
        raise ValueError("modules as Ray actors run asynchronously: schedule must be 'async'")
    if cfg.meta:
        raise ValueError("modules as Ray actors: meta-modules (--meta) are not supported")
    if cfg.crash:
        raise ValueError("modules as Ray actors: --crash is not supported (kill an actor instead)")


def _actor_identity() -> dict:
    return {"actor_id": ray.get_runtime_context().get_actor_id(), "pid": os.getpid()}


class RealTimeLoop:
    """A module actor's ``rt.loop``: asyncio timers, wall-clock time, messages as Ray calls."""

    def __init__(self, time_unit: float, loss: float, seed: str) -> None:
        self.time_unit = time_unit
        self.loss = loss
        self.rng = random.Random(seed)
        self.t0 = time.time()
        self.messages = 0  # protocol messages (hops), as EventLoop counts them
        self.lost = 0
        self.by_kind: dict[int, int] = {}
        self.ray_calls = {"modules": 0, "physics": 0}  # Ray calls this actor made, by callee
        self.latency = {"hop_s": 0.0, "hops": 0, "physics_s": 0.0, "physics": 0}  # measured
        self.stopped = False
        self.errors: list[str] = []
        self.before_event: Callable[[], None] = lambda: None

    @property
    def now(self) -> float:
        return (time.time() - self.t0) / self.time_unit

    def time(self) -> float:
        return self.now

    def call_later(self, delay: float, fn: Callable[..., Any], *args: Any) -> None:
        asyncio.get_running_loop().call_later(delay * self.time_unit, self.run, fn, args)

    def run(self, fn: Callable[..., Any], args: tuple) -> None:
        """Run one event (a timer or a delivered message); an exception is kept for the report
        (asyncio and fire-and-forget Ray calls would drop it)."""
        if self.stopped:
            return
        self.before_event()
        try:
            fn(*args)
        except Exception:
            self.errors.append(traceback.format_exc())

    def send(self, deliver: Callable[[tuple], Any], msg: tuple, hops: int = 1) -> None:
        hops = max(1, hops)
        self.messages += hops
        self.by_kind[msg[0]] = self.by_kind.get(msg[0], 0) + hops
        if self.loss > 0.0:
            for _ in range(hops):
                if self.rng.random() < self.loss:
                    self.lost += 1
                    return
        deliver(msg)


class Peer:
    """Another module as this module's ``rt.modules[j]``: ``receive`` is a Ray call."""

    def __init__(self, handle: Any, calls: dict[str, int]) -> None:
        self.handle = handle
        self.calls = calls

    def receive(self, msg: tuple) -> None:
        self.calls["modules"] += 1
        self.handle.receive.remote(msg, time.time())  # the send time: the receiver measures the hop


Reading = tuple[tuple[int, int], tuple[int, ...]]  # (place, Physics.sense)


class Hardware:
    """A module actor's ``rt.physics``: its own sensors, encoder, actuators and state register.
    Place and sensing are a register the physics actor writes whenever they change
    (``update``): reading it is local, so an event never blocks the actor on a Ray call; only
    actuation (``move``) waits for the physics' answer."""

    def __init__(
        self,
        ident: int,
        physics: Any,
        calls: dict[str, int],
        latency: dict[str, float],
        reading: Reading | None = None,
    ) -> None:
        self.id = ident
        self.physics = physics
        self.calls = calls
        self.latency = latency
        self._reading = reading
        self._version = -1
        self.pos = _Encoder(self)
        self.reads = 0  # register reads (none of them a Ray call)

    def _call(self, method: str, *args: Any) -> Any:
        self.calls["physics"] += 1
        t = time.time()
        out = ray.get(getattr(self.physics, method).remote(*args))
        self.latency["physics_s"] += time.time() - t
        self.latency["physics"] += 1
        return out

    def _own(self, module: int) -> None:
        if module != self.id:
            raise ValueError(f"module {self.id} reaches only its own hardware, not module {module}'s")

    def reading(self) -> Reading:
        if self._reading is None:
            raise RuntimeError(f"module {self.id}: no hardware reading yet (connect first)")
        self.reads += 1
        return self._reading

    def update(self, version: int, reading: Reading) -> None:
        """The physics writes the register; an older write arriving late is ignored."""
        if version > self._version:
            self._version = version
            self._reading = reading

    def sense(self, module: int) -> tuple[int, ...]:
        self._own(module)
        return self.reading()[1]

    @property
    def at(self) -> dict[tuple[int, int], int]:
        """Who is docked on each face connector, by cell (what ``Physics.at`` answers for them)."""
        (x, y), sensed = self.reading()
        return {(x + fx, y + fy): n for (fx, fy), n in zip(FACES, sensed[8:12], strict=True) if n >= 0}

    def move(self, module: int, d: int, actuator: int | None = None) -> bool:
        ok, version, reading = self._call("move", module, d, actuator)
        if ok and module == self.id and reading is not None:  # my own move: my register now
            self.update(version, reading)
        return bool(ok)

    def set_state(self, module: int, s: int) -> None:
        self._own(module)
        self.calls["physics"] += 1
        self.physics.set_state.remote(module, s)


class _Encoder:
    """``rt.physics.pos[own id]``: where the module's encoder says it is."""

    def __init__(self, hardware: Hardware) -> None:
        self.hardware = hardware

    def __getitem__(self, module: int) -> tuple[int, int]:
        self.hardware._own(module)
        return self.hardware.reading()[0]


class ModuleRuntime:
    """What a module's ``rt`` is in its own actor (the in-process one is ``runner.Runtime``)."""

    def __init__(self, cfg: RunConfig, rules: RuleSet, ident: int, time_unit: float) -> None:
        self.cfg = cfg
        self.rules = rules
        self.compiled, self.tested, self.window = rule_view(rules)
        self.meta = None
        self.flood = None
        self.stats = dict.fromkeys(STAT_KEYS, 0)
        self.loop = RealTimeLoop(time_unit, cfg.loss, f"{cfg.seed}:{ident}")
        self.ident = ident
        self.physics: Hardware | None = None
        self.modules: list[Peer] = []
        self._bookkeeper: Any = None

    def connect(self, physics: Any, peers: list[Any], reading: Reading) -> None:
        calls = self.loop.ray_calls
        self.physics = Hardware(self.ident, physics, calls, self.loop.latency, reading)
        self.modules = [Peer(h, calls) for h in peers]
        self._bookkeeper = physics

    def record(self, module: Module, k: int) -> None:
        self.loop.ray_calls["physics"] += 1
        self._bookkeeper.record.remote(module.id, k)

    def turn_done(self, module: Module) -> None:
        self.loop.ray_calls["physics"] += 1
        self._bookkeeper.turn_done.remote(module.id)
        self.next_wake(module)

    def next_wake(self, module: Module, backoff: bool = False) -> None:
        rng = self.loop.rng
        delay = rng.expovariate(1.0 / self.cfg.sleep_mean)
        if backoff:
            delay += rng.expovariate(1.0 / self.cfg.backoff_mean)
        self.loop.call_later(delay, module.wake)


class ModuleHost:
    """The body of one module's (async) Ray actor."""

    def __init__(
        self, cfg: RunConfig, rules: RuleSet, ident: int, pos: tuple[int, int], state: int, time_unit: float
    ) -> None:
        self.rt = ModuleRuntime(cfg, rules, ident, time_unit)
        self.module = Module(self.rt, ident, pos, state)

    async def identity(self) -> dict:
        return {"module": self.module.id, **_actor_identity()}

    async def connect(self, physics: Any, peers: list[Any], reading: Reading) -> None:
        self.rt.connect(physics, peers, reading)

    async def hardware(self, version: int, reading: Reading) -> None:
        """The physics actor writes this module's sensor register (after a move near it)."""
        if self.rt.physics is not None:
            self.rt.physics.update(version, reading)

    async def start(self) -> None:
        self.rt.loop.t0 = time.time()
        self.rt.next_wake(self.module)

    async def receive(self, msg: tuple, sent: float) -> None:
        loop = self.rt.loop
        if not loop.stopped:
            loop.latency["hop_s"] += time.time() - sent
            loop.latency["hops"] += 1
        loop.run(self.module.receive, (msg,))

    async def stop(self) -> dict:
        loop = self.rt.loop
        loop.stopped = True
        return {
            "module": self.module.id,
            "turns": self.module.turns,
            "messages": loop.messages,
            "lost": loop.lost,
            "by_kind": dict(loop.by_kind),
            "stats": dict(self.rt.stats),
            "ray_calls": dict(loop.ray_calls),
            "latency": dict(loop.latency),
            "hardware_reads": self.rt.physics.reads if self.rt.physics is not None else 0,
            "errors": list(loop.errors),
        }


class PhysicsHost:
    """The body of the physics actor: the lattice and the bookkeeping no module sees."""

    def __init__(self, cfg: RunConfig, rules: RuleSet) -> None:
        self.rt = Runtime(cfg, rules)
        self.done = False
        self.owed: dict[int, int] = {}  # moves made whose record has not come yet, per mover
        self.refused_after_end = 0
        self.t0 = self.t_end = 0.0
        self.hosts: list[Any] = []  # the module actors, whose sensor registers this one writes
        self.version = 0  # of the register writes (a later one wins)
        self.pushes = 0

    def attach(self, hosts: list[Any]) -> None:
        self.hosts = hosts

    def identity(self) -> dict:
        return _actor_identity()

    def layout(self) -> list[tuple[tuple[int, int], int]]:
        phys = self.rt.physics
        return list(zip(phys.pos, phys.state, strict=True))

    def start(self) -> None:
        self.t0 = time.time()

    def hardware(self, module: int) -> Reading:
        phys = self.rt.physics
        return phys.pos[module], phys.sense(module)

    def readings(self) -> list[Reading]:
        return [self.hardware(i) for i in range(len(self.rt.physics.pos))]

    def move(self, module: int, d: int, actuator: int | None) -> tuple[bool, int, Reading | None]:
        """Actuate; on a move, write the new sensing into the register of every module whose
        sensing changed (the mover and the modules round its old and new cells)."""
        if self.done:
            self.refused_after_end += 1
            return False, self.version, None
        phys = self.rt.physics
        old = phys.pos[module]
        ok = phys.move(module, d, actuator=actuator)
        if not ok:
            return False, self.version, None
        self.owed[module] = self.owed.get(module, 0) + 1
        self.version += 1
        new = phys.pos[module]
        touched = {module}
        for x, y in (old, new):
            for dx, dy in MOORE:
                m = phys.at.get((x + dx, y + dy))
                if m is not None:
                    touched.add(m)
        for m in touched:
            if m != module or actuator not in (None, module):  # the mover's own call returns it
                self.hosts[m].hardware.remote(self.version, self.hardware(m))
                self.pushes += 1
        return True, self.version, self.hardware(module)

    def set_state(self, module: int, s: int) -> None:
        if not self.done or self.owed.get(module, 0):  # a move's new state still lands
            self.rt.physics.set_state(module, s)

    def record(self, module: int, k: int) -> None:
        owed = self.owed.get(module, 0)
        if owed:
            self.owed[module] = owed - 1
        elif self.done:  # a state change after the end
            return
        self.rt.record(self.rt.modules[module], k)

    def turn_done(self, module: int) -> None:
        if self.done:
            return
        self.rt.count_turn()
        if self.rt.rounds_done >= self.rt.cfg.rounds:
            self.done = True
            self.t_end = time.time()

    def status(self) -> bool:
        return self.done

    def result(self, reports: list[dict], time_unit: float) -> dict:
        """``run_messages``' result, with the modules' own counts summed into it."""
        rt = self.rt
        end = self.t_end if self.done else time.time()
        loop = rt.loop
        loop.now = (end - self.t0) / time_unit
        loop.messages = sum(r["messages"] for r in reports)
        loop.lost = sum(r["lost"] for r in reports)
        loop.by_kind = {}
        for r in reports:
            for kind, v in r["by_kind"].items():
                loop.by_kind[kind] = loop.by_kind.get(kind, 0) + v
            for key, v in r["stats"].items():
                rt.stats[key] += v
        out = rt.result()
        out["wall_seconds"] = round(end - self.t0, 3)
        out["refused_after_end"] = self.refused_after_end
        out["hardware_pushes"] = self.pushes
        out["hardware_reads"] = sum(r["hardware_reads"] for r in reports)
        out["positions"] = [list(p) for p in rt.physics.pos]
        return out


def run_on_ray_actors(
    cfg: RunConfig,
    time_unit: float = DEFAULT_TIME_UNIT,
    num_cpus: int | None = 2,
    rules: RuleSet | None = None,
    poll: float = 0.02,
) -> dict:
    """One run with every module its own Ray actor and the physics one more (module docstring).

    ``time_unit`` is the seconds per unit of virtual time (timers: sleeps, time-outs, leases).
    Starts Ray with ``num_cpus`` if it is not running (every actor asks for 0 CPUs, so any
    number share the machine) and leaves it running. The result has ``run_messages``' keys and
    ``backend``, ``ray_actors``, ``wall_seconds`` (from the start signal to the last round),
    ``setup_seconds``, ``time_unit``, ``ray_calls`` (made by the module actors, by callee),
    ``ray_calls_per_second``, ``hop_latency_ms`` (mean, send to delivery of a module-to-module
    call), ``physics_call_ms`` (mean round trip of an actuation: the one call a module waits for;
    sensor reads are local, ``hardware_reads`` of them, written by ``hardware_pushes``), ``actors`` (per module: actor id and process id),
    ``physics_actor``, ``module_turns`` and ``positions`` (where each module ended). Not
    reproducible per seed: the asynchrony is real.
    """
    check_config(cfg)
    if not time_unit > 0:
        raise ValueError(f"time_unit must be positive seconds, got {time_unit}")
    rules = rules if rules is not None else load_rules(cfg.rules)
    if not ray.is_initialized():
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    setup0 = time.time()
    physics: Any = ray.remote(num_cpus=0)(PhysicsHost).remote(cfg, rules)
    layout = ray.get(physics.layout.remote())
    readings = ray.get(physics.readings.remote())
    module_actor: Any = ray.remote(num_cpus=0)(ModuleHost)
    hosts: list[Any] = [
        module_actor.remote(cfg, rules, i, p, s, time_unit) for i, (p, s) in enumerate(layout)
    ]
    try:
        actors = ray.get([h.identity.remote() for h in hosts])
        physics_actor = ray.get(physics.identity.remote())
        ray.get([h.connect.remote(physics, hosts, r) for h, r in zip(hosts, readings, strict=True)])
        ray.get(physics.attach.remote(hosts))
        setup = time.time() - setup0
        ray.get(physics.start.remote())
        ray.get([h.start.remote() for h in hosts])
        start = time.time()
        limit = cfg.rounds * (cfg.sleep_mean + 2 * cfg.sense_timeout) * cfg.max_time_factor * time_unit
        while not ray.get(physics.status.remote()) and time.time() - start < limit:
            time.sleep(poll)
        reports: list[dict] = ray.get([h.stop.remote() for h in hosts])
        out: dict = ray.get(physics.result.remote(reports, time_unit))
    finally:
        for h in [*hosts, physics]:
            ray.kill(h)
    errors = [e for r in reports for e in r["errors"]]
    if errors:
        raise RuntimeError(f"{len(errors)} module events failed; the first:\n{errors[0]}")
    calls = {"modules": 0, "physics": 0}
    for r in reports:
        for key, v in r["ray_calls"].items():
            calls[key] += v
    total = sum(calls.values())
    lat = {k: sum(r["latency"][k] for r in reports) for k in reports[0]["latency"]} if reports else {}
    hop_ms = 1000 * lat["hop_s"] / lat["hops"] if lat.get("hops") else 0.0
    physics_ms = 1000 * lat["physics_s"] / lat["physics"] if lat.get("physics") else 0.0
    wall = out["wall_seconds"]
    out.update(
        backend="ray",
        ray_actors="modules",
        time_unit=time_unit,
        setup_seconds=round(setup, 3),
        ray_calls=total,
        ray_calls_by_callee=calls,
        ray_calls_per_second=total / wall if wall else 0.0,
        hop_latency_ms=round(hop_ms, 3),
        physics_call_ms=round(physics_ms, 3),
        module_turns=[r["turns"] for r in reports],
        actors=actors,
        physics_actor=physics_actor,
    )
    return out
