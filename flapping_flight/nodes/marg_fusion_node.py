"""marg_fusion_node: MARG attitude fusion, one 500 Hz tick at a time, driven by the IMU stream.

Subscribes imu/data_raw and imu/mag, publishes imu/data and /diagnostics. The raw samples are
cut into the stack's control ticks [t_k, t_(k+1)) (`TickAssembler`; the tick is stack.yaml
``controller.supervisor.nominal_dt``, read from the file). A tick closes when each stream has
delivered its last sample of the tick (the newest sample plus the stream's sample spacing reaches
t_(k+1)) or a sample of a later tick; each stream is judged on its own samples because the
executor hands over the two topics in either order. A stream silent while the other is two ticks
further counts as complete, so a dead magnetometer slows nothing but its own fusion (the
lockstep plant is never more than one tick ahead, so this never changes a lockstep run). On
each closed tick k the node calls `FlightStack.attitude_step` (t_(k+1), imu, mag) on a
MARG-only part of the stack and publishes imu/data stamped t_(k+1) (`convert.fused_imu_msg`):
the fused attitude (``orientation_covariance[0]`` = -1 while not healthy), the bias-corrected
rates and the tick's mean specific force, exactly as `flapping_flight.stack.tick_imu_sample`.

Parameters: ``marg.*`` (stack.yaml ``marg_fusion_node.marg``, plus ``marg.wingbeat_frequency``
and ``marg.gravity`` whose defaults are vehicle.yaml ``vehicle.drive.frequency`` and sim.yaml
``sim.gravity``) and ``node.*`` (stack_nodes.yaml). A valid runtime update of ``marg.*``
restarts the filter (the estimate is unhealthy until it has realigned: change it on the
ground); an invalid one is rejected with the reason.
"""

from __future__ import annotations

from flapping_flight.config import ConfigError
from flapping_flight.estimation import MargConfig, MargFilter
from flapping_flight.estimation.load import (load_gravity, load_wingbeat_frequency, MARG_KEY,
                                             MARG_NODE)
from flapping_flight.interfaces import (DIAGNOSTICS, IMU_FUSED, IMU_RAW, MAG, qos_overriding,
                                        qos_profile)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import after_tick, diagnostic_array, OK, WARN
from flapping_flight.nodes.executor import TAKES_PER_WAKE
from flapping_flight.nodes.params import ConfigParameters, ParameterFileError
from flapping_flight.nodes.runner import run_node
from flapping_flight.nodes.stack_nodes import (check_overrides, FusionNodeConfig, NODE_KEY,
                                               node_settings, Periodic, seconds_ns,
                                               stack_part, stack_period, stack_section,
                                               TickAssembler)
from rclpy.node import Node

IMU_STREAM = 'imu'
MAG_STREAM = 'mag'


class MargFusionNode(Node):
    """The MARG filter between the raw IMU/magnetometer topics and imu/data."""

    def __init__(self) -> None:
        super().__init__(MARG_NODE)
        section = stack_section(MARG_NODE, MARG_KEY)
        try:
            injected = {'wingbeat_frequency': load_wingbeat_frequency(),
                        'gravity': load_gravity()}
        except (ConfigError, FileNotFoundError) as exc:
            raise ParameterFileError(f'{MARG_NODE}: {exc}') from exc
        self._marg = ConfigParameters(self, MARG_KEY, MargConfig, {**section, **injected},
                                      on_change=self._on_marg_change)
        self._node = ConfigParameters(self, NODE_KEY, FusionNodeConfig,
                                      node_settings(MARG_NODE), on_change=self._on_node_change)
        check_overrides(self, (MARG_KEY, NODE_KEY))
        self.period = stack_period()
        self.stack = stack_part(marg=self._marg.value)
        self.assembler: TickAssembler = TickAssembler(self.period, (IMU_STREAM, MAG_STREAM))
        self._diag = Periodic(self._node.value.diagnostics_period)
        self.ticks = 0
        self._last: tuple[float, bool] | None = None
        self._pub = self.create_publisher(IMU_FUSED.msg_type, IMU_FUSED.name,
                                          qos_profile(IMU_FUSED.qos))
        self._diag_pub = self.create_publisher(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                               qos_profile(DIAGNOSTICS.qos))
        # Raw: the hot path decodes and encodes its CDR itself (`wire`).
        self._subs = {
            IMU_STREAM: self.create_subscription(IMU_RAW.msg_type, IMU_RAW.name, self._on_imu,
                                                 qos_profile(IMU_RAW.qos), raw=True,
                                                 qos_overriding_options=qos_overriding()),
            MAG_STREAM: self.create_subscription(MAG.msg_type, MAG.name, self._on_mag,
                                                 qos_profile(MAG.qos), raw=True,
                                                 qos_overriding_options=qos_overriding())}
        self._burst_unknown = set(self._subs)
        self.get_logger().info(
            f'MARG fusion ready: {self.period * 1e3:g} ms ticks, prefilter '
            f'{self._marg.value.window * 1e3:.3g} ms')

    # ------------------------------------------------------------------ parameters
    def _on_marg_change(self, cfg: MargConfig) -> None:
        self.stack.marg = MargFilter(cfg)
        self.get_logger().warn('marg parameters changed: filter restarted (unhealthy until it '
                               'has realigned)')

    def _on_node_change(self, cfg: FusionNodeConfig) -> None:
        self._diag = Periodic(cfg.diagnostics_period)

    # ------------------------------------------------------------------- samples
    def _on_imu(self, buf: bytes) -> None:
        sample = wire.imu_sample(buf)
        self._run(self.assembler.add(IMU_STREAM, seconds_ns(sample.t), sample))

    def _on_mag(self, buf: bytes) -> None:
        sample = wire.mag_sample(buf)
        self._run(self.assembler.add(MAG_STREAM, seconds_ns(sample.t), sample))

    def _learn_burst(self) -> None:
        """Let the executor take a tick's samples of a stream in one wake-up, once known.

        The assembler closes a tick on its streams' samples in any interleaving, and one tick
        at a time a stream is never two ticks ahead of the other (`TickAssembler`): one wake-up
        less per tick than one sample per stream each (the plant publishes two of each).
        """
        for stream in list(self._burst_unknown):
            n = self.assembler.samples_per_tick(stream)
            if n is not None:
                setattr(self._subs[stream], TAKES_PER_WAKE, n)
                self._burst_unknown.discard(stream)

    def _run(self, closed: list) -> None:
        if self._burst_unknown:
            self._learn_burst()
        for k, samples in closed:
            t = self.assembler.tick_end(k)
            att, tick_imu = self.stack.attitude_step(t, samples[IMU_STREAM], samples[MAG_STREAM])
            self._pub.publish(wire.fused_imu(t, att.quat, att.omega, tick_imu.accel,
                                             att.healthy))
            self.ticks += 1
            if self._last is None:
                self.get_logger().info(f'first tick: t={t:.3f} s, {len(samples[IMU_STREAM])} IMU '
                                       f'and {len(samples[MAG_STREAM])} magnetometer samples')
            if self._last is not None and self._last[1] != att.healthy:
                self.get_logger().info(f'attitude {"healthy" if att.healthy else "unhealthy"} '
                                       f'at t={t:.3f} s')
            self._last = (t, att.healthy)
            if self._diag.due(t):
                after_tick(self, self._diagnostics, t, att)

    def _diagnostics(self, t: float, att) -> None:
        marg = self.stack.marg
        level, message = (OK, 'fusing') if att.healthy else (
            WARN, 'aligning' if not marg.aligned else 'IMU silent')
        values = {'ticks': self.ticks, 'healthy': att.healthy, 'aligned': marg.aligned,
                  'fast_phase': att.fast, 'sim_time': t}
        values.update({f'tick_{k}': v for k, v in self.assembler.counters.items()})
        values.update({f'rejected_{k}': v for k, v in marg.rejected.items()})
        self._diag_pub.publish(diagnostic_array(convert.to_stamp(t), MARG_NODE, level, message,
                                                values))


def main(args: list[str] | None = None) -> int:
    """Run marg_fusion_node."""
    return run_node(MargFusionNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
