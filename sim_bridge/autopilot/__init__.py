"""The simulated autopilot: a MAVLink vehicle any client can fly, split by protocol job.

``vehicle`` (:class:`~sim_bridge.autopilot.vehicle.MavlinkVehicle`: state, public API, physics step; every public
name is importable from there), ``codec`` (framing, addressing, rejections, signing, SETUP_SIGNING),
``streams`` (telemetry and message builders), ``params_protocol``, ``commands`` (COMMAND_LONG/INT, SET_MODE,
setpoints), ``modes`` (mode entry, RTL, guidance), ``mission_protocol`` (transfer and AUTO), ``profiles``
(``ardupilot``, ``px4``, ``legacy``), ``transport`` (the asyncio UDP/TCP driver, ``VehicleServer``),
``common`` (constants).
"""
