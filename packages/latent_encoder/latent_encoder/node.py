"""latent_encoder node: camera/image_raw (+ sim/step for episode boundaries) -> latent."""

from __future__ import annotations

import time

import torch
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import Latent, StepInfo
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from dlgpd_common.diagnostics import OK, WARN, microseconds, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.stamps import stamp_ns
from dlgpd_common.total import TotalNode
from latent_encoder.checkpoint import load_encoder
from latent_encoder.stream import (
    DESCRIPTIONS,
    DROP_REASONS,
    EncoderConfig,
    Frame,
    LatentStream,
)


class LatentEncoderNode(TotalNode):
    def __init__(self) -> None:
        super().__init__("latent_encoder")
        self.config: EncoderConfig = declare_config(self, EncoderConfig, DESCRIPTIONS)
        torch.set_num_threads(self.config.threads)
        encoder = load_encoder(self.config.model)
        self.model_id = encoder.checkpoint_id
        self.stream = LatentStream(encoder, self.config)
        self._stamps: dict[int, object] = {}
        self._last: tuple[int, Latent] | None = None  # (frame stamp, latent) published last
        qos = QoSProfile(depth=self.config.qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.latent_pub = self.create_publisher(Latent, "latent", qos)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # StepInfo first: when both are ready in one wait, the step event is handled first
        self.create_subscription(StepInfo, "sim/step", self._on_step, qos)
        self.create_subscription(Image, "camera/image_raw", self._on_image, qos)
        # armed only while a frame waits for its step information (no idle wake-ups)
        self._poll = self.create_timer(max(0.005, self.config.step_wait / 2), self._on_poll)
        self._poll.cancel()
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"latent_encoder: model {self.config.model} ({self.model_id}), "
            f"{encoder.network.name} network at {encoder.network.resolution} px, latent "
            f"dim {encoder.network.latent_dim}"
        )

    def _on_step(self, msg: StepInfo) -> None:
        self._emit(
            self.stream.push_step(
                stamp_ns(msg.header.stamp), int(msg.episode), int(msg.step), msg.episode_end
            )
        )

    def _on_image(self, msg: Image) -> None:
        stamp = stamp_ns(msg.header.stamp)
        frame = Frame(stamp, msg.encoding, msg.height, msg.width, msg.step, bytes(msg.data))
        self._stamps[stamp] = msg.header
        out, reason = self.stream.push_frame(frame, time.monotonic())
        if self.stream.waiting and self.config.step_wait > 0 and self._poll.is_canceled():
            self._poll.reset()
        if reason == "stamp" and self._last is not None and self._last[0] == stamp:
            # a lockstep sim publishes a frame again when nobody answered it: answer it again
            self.stream.counters["republished"] += 1
            self.latent_pub.publish(self._last[1])
            return
        if reason is not None:
            self._stamps.pop(stamp, None)
            if self.stream.dropped[reason] == 1:
                self.get_logger().warning(
                    f"dropped a frame ({reason}: {msg.encoding} {msg.width}x{msg.height}, step "
                    f"{msg.step}, {len(msg.data)} bytes; expected rgb8 "
                    f"{self.config.image_size}x{self.config.image_size}); further drops of "
                    "this kind are only counted in /diagnostics"
                )
        self._emit(out)

    def _on_poll(self) -> None:
        self._emit(self.stream.poll(time.monotonic()))
        if not self.stream.waiting:
            self._poll.cancel()

    def _emit(self, latents) -> None:
        for latent in latents:
            header = self._stamps.pop(latent.stamp, None)
            msg = Latent(
                mean=[float(x) for x in latent.mean],
                std=[float(x) for x in latent.std],
                model_id=self.model_id,
                episode=latent.episode,
                step=latent.step,
            )
            if header is not None:
                msg.header = header
            self.latent_pub.publish(msg)
            self._last = (latent.stamp, msg)
        if len(self._stamps) > 100:  # headers of frames that never produced a latent
            for key in sorted(self._stamps)[:-10]:
                del self._stamps[key]

    def _publish_diagnostics(self) -> None:
        counts, dropped = self.stream.counters, self.stream.dropped
        keys = ("encoded", "restarts", "frames_without_step_info", "republished")
        values = {k: counts[k] for k in keys} | {f"dropped_{r}": dropped[r] for r in DROP_REASONS}
        if self.stream.encode_seconds:  # the node's own compute per frame, newest 1000 frames
            values |= microseconds("encode", self.stream.encode_seconds)
        publish_counters(
            self,
            self.diag_pub,
            values,
            WARN if sum(dropped.values()) else OK,
            f"{counts['encoded']} latents, {sum(dropped.values())} dropped",
            self.model_id,
        )


def main(args=None) -> None:
    spin_node(LatentEncoderNode, args)


if __name__ == "__main__":
    main()
