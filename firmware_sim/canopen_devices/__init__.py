"""Emulated CANopen devices: the robot of :mod:`firmware_sim.firmware` behind a CiA 402 drive and a CiA 404
force sensor (docs/emulator.md, "CANopen devices"; EDS: ``device_profiles/anklebot_{drive,force}.eds``).

Same plant, patient and sensor models (:func:`~firmware_sim.firmware.build_robot`,
:func:`~firmware_sim.firmware.physics_step`); only the device front end differs. Each node is a
:class:`canopen.LocalNode` for its object dictionary (from the EDS) and its SDO server (expedited and
segmented); NMT slave, heartbeat producer, EMCY producer and the PDOs are driven by
:meth:`CanopenEmulator.tick` in emulator time (LocalNode's own heartbeat and PDO timers are wall-clock
threads, not lockstep).

One tick = one period ``Ts = 1 / rate_hz``; a SYNC (COB-ID 0x80) starts one:

1. synchronous RPDO data received since the last SYNC takes effect (controlword 0x6040, target torque 0x6071);
2. drive: watchdogs (RPDO1 deadline 0x1400 sub 5, SYNC timeout = 3 x 0x1006; fault + EMCY 0x8250 /
   0x8100), injected faults, the CiA 402 state machine on the controlword (fault reset on a 0 -> 1 edge of
   bit 7), then the torque: ``0x6071`` per mille of ``0x6076``, clipped to ``0x6072`` and the actuator limit,
   slew-limited by ``0x6087``, applied only in OPERATION ENABLED with mode 10 (cyclic synchronous torque);
3. patient + plant over ``Ts``;
4. samples: ``0x6064`` position (drive increments), ``0x606C`` velocity (inc/s), ``0x6077`` torque actual
   (the drive's current measurement, per mille), ``0x6041`` statusword; force sensor ``0x6130`` sub 1
   (counts of 10^-3 N, minus the offset 0x6124) and ``0x6150`` overload bits;
5. the TPDOs (NMT OPERATIONAL only) with the mapping read from the object dictionary (a master may remap by
   SDO), heartbeats every ``0x1017`` ms, the sim channel (SIM_TRUTH/SIM_DISPLAY of the DBC).

:meth:`CanopenEmulator.poll` (lockstep: one tick per SYNC waiting, in bus order) serves deterministic tests;
:meth:`CanopenEmulator.run` (its own thread or process) ticks on every SYNC as it arrives and free-runs at
``idle_hz`` when no SYNC came for ``sync_wait_s``, so heartbeats, watchdogs and the plant go on without a
master.
"""

from firmware_sim.canopen_devices.drive import DS402, STATUSWORD, Cia402Drive, ds402_next
from firmware_sim.canopen_devices.emulator import CanopenEmulator, make_emulator
from firmware_sim.canopen_devices.force_sensor import ForceSensor
from firmware_sim.canopen_devices.node import Node, Pdo, register_bits

__all__ = [
    "DS402",
    "STATUSWORD",
    "CanopenEmulator",
    "Cia402Drive",
    "ForceSensor",
    "Node",
    "Pdo",
    "ds402_next",
    "make_emulator",
    "register_bits",
]
