"""SfMLitModule: wires depth, pose-intrinsics and flow nets -> geometry -> losses -> logging.

One training step (AF-SfMLearner's alternating scheme when a flow model is present):

1. *flow step*: the optical-flow ("position") net registers each source onto the target;
   its photometric (against the detached refined target) and smoothness losses update the
   flow optimiser only.
2. *main step*: depth, pose(-intrinsics) and the appearance-flow ("transform") net against
   the refined target, with the transform constraint (L_ax) and residual smoothness (L_rs).

Both steps come from one forward pass: the transform net sees the registration detached,
so the two objectives share no parameter and AF-SfMLearner's second forward pass would
only recompute the same tensors.

Without a flow model (``model/flow=none``) only the main step runs, Monodepth2-style.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence

import lightning as L
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as activation_checkpoint

from endosfm3d.batch import Batch, SfMOutput
from endosfm3d.geometry import disp_to_depth, pose_from_axis_angle, warp_image
from endosfm3d.losses import (
    LossConfig,
    edge_aware_smoothness,
    masked_mean,
    min_reprojection,
    photometric_error,
)
from endosfm3d.losses.appearance import flow_smoothness, residual_smoothness, transform_constraint
from endosfm3d.metrics.intrinsics import INTRINSICS_COLUMNS, intrinsics_parameters
from endosfm3d.models.depth.depth_anything import RandomWeightsWarning
from endosfm3d.models.flow import AppearanceFlowOutput

log = logging.getLogger(__name__)

INTRINSICS_SOURCES = ("fixed", "predicted")
CONFIG_KEY = "endosfm3d_config"
RNG_KEY = "endosfm3d_rng_states"


def _under(name: str, path: str) -> bool:
    """Whether parameter ``name`` is ``path`` or lies under the module ``path``."""
    return name == path or name.startswith(path + ".")


class SfMLitModule(L.LightningModule):
    """Self-supervised depth, motion and intrinsics from monocular video.

    Args:
        depth: depth net; ``forward(images) -> list`` of sigmoid disparities per scale.
        pose: pose-intrinsics net; ``forward(a, b)`` -> axis_angle, translation, K.
        intrinsics: "fixed" warps with the dataset's K; "predicted" with the head's K.
        adapter: applied to the depth net once (``adapter.apply(depth)``); None trains all.
        flow: optional AF-SfMLearner appearance-flow model (position + transform nets).
        loss: loss weights, see :class:`endosfm3d.losses.LossConfig`.
        optimizer: partial optimiser for the main step (``params -> Optimizer``).
        flow_optimizer: partial optimiser for the flow step (defaults to ``optimizer``).
        scheduler: partial LR scheduler applied to every optimiser, stepped per epoch.
        alternating: AF-SfMLearner's two optimiser steps; False trains everything jointly.
        accumulate_grad_batches: optimiser steps every this many batches (the Trainer's option
            does not apply to manual optimisation).
        frame_ids: frame offsets of a sample, target first.
        min_depth, max_depth: range of ``disp_to_depth``.
        lr_multipliers: learning-rate factors by module path, e.g.
            ``{"pose.intrinsics_head": 10}`` for every parameter under that module (the
            longest matching path wins, others get 1).
        channels_last: run the nets on NHWC tensors (weights and inputs), which oneDNN
            convolves faster on CPU (measured: ResNet flow nets -12 %, DA2 -7 % per forward +
            backward at 256x320); the same results up to float rounding.
        recompute_photometric: keep only the inputs of each photometric error for backward
            and recompute its SSIM there (``torch.utils.checkpoint``): the full-resolution
            SSIM intermediates of every scale and source otherwise dominate peak memory.
    """

    def __init__(
        self,
        depth: nn.Module,
        pose: nn.Module,
        intrinsics: str = "fixed",
        adapter=None,
        flow: nn.Module | None = None,
        loss: LossConfig | DictConfig | dict | None = None,
        optimizer: Callable | None = None,
        flow_optimizer: Callable | None = None,
        scheduler: Callable | None = None,
        alternating: bool = True,
        accumulate_grad_batches: int = 1,
        frame_ids: Sequence[int] = (0, -1, 1),
        min_depth: float = 0.1,
        max_depth: float = 150.0,
        lr_multipliers: dict[str, float] | None = None,
        channels_last: bool = True,
        recompute_photometric: bool = True,
    ):
        super().__init__()
        if intrinsics not in INTRINSICS_SOURCES:
            raise ValueError(
                f"model.intrinsics must be one of {INTRINSICS_SOURCES}, got {intrinsics!r}"
            )
        if adapter is not None:
            adapter.apply(depth)
        self.depth = depth
        self.pose = pose
        self.flow = flow
        self.intrinsics = intrinsics
        if isinstance(loss, DictConfig):
            loss = OmegaConf.to_container(loss)
        self.loss_cfg = loss if isinstance(loss, LossConfig) else LossConfig(**(loss or {}))
        self.optimizer_factory = optimizer or (lambda params: torch.optim.Adam(params, lr=1e-4))
        self.flow_optimizer_factory = flow_optimizer or self.optimizer_factory
        self.scheduler_factory = scheduler
        self.alternating = alternating and flow is not None
        if accumulate_grad_batches < 1:
            raise ValueError(f"accumulate_grad_batches must be >= 1, got {accumulate_grad_batches}")
        self.accumulate_grad_batches = accumulate_grad_batches
        self.frame_ids = tuple(frame_ids)
        self.min_depth, self.max_depth = min_depth, max_depth
        self.lr_multipliers = dict(lr_multipliers or {})
        trainable = [name for name, p in self.named_parameters() if p.requires_grad]
        for prefix in self.lr_multipliers:
            if not any(_under(name, prefix) for name in trainable):
                raise ValueError(f"model.lr_multipliers: no trainable parameter under {prefix!r}")
        self.run_config: dict | None = None
        self.automatic_optimization = False
        self.recompute_photometric = recompute_photometric
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.to(memory_format=self.memory_format)

    def net_input(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) images in the nets' memory format."""
        return images.contiguous(memory_format=self.memory_format)

    # ----------------------------------------------------------------- networks -> geometry
    def predict_depth(self, images: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """Disparities per scale and full-resolution depths per scale.

        Args:
            images: (B, 3, H, W) in [0, 1].
        """
        disparities = [d.float() for d in self.depth(self.net_input(images))]
        size = images.shape[-2:]
        depths = []
        for disp in disparities:
            disp_full = F.interpolate(disp, size=size, mode="bilinear", align_corners=False)
            depths.append(disp_to_depth(disp_full, self.min_depth, self.max_depth)[1])
        return disparities, depths

    def predict_motion(self, target: Tensor, source: Tensor, offset: int):
        """``T_source_from_target`` (B, 4, 4) and the predicted K (B, 3, 3) for one pair.

        The earlier frame always goes first into the pose net and the motion of the later
        one is inverted, as Monodepth2 does, so the net sees pairs in temporal order.
        """
        (T,), (K,) = self.predict_motions(target, [source], [offset])
        return T, K

    def predict_motions(
        self, target: Tensor, sources: Sequence[Tensor], offsets: Sequence[int]
    ) -> tuple[list[Tensor], list[Tensor]]:
        """:meth:`predict_motion` of every (target, source) pair in one batched pose-net call.

        One call of batch ``len(sources) * B`` instead of one per source: fewer, larger
        convolutions; in training mode the pose net's batch-norm statistics are then taken over
        all pairs of the batch.
        """
        target = self.net_input(target)
        sources = [self.net_input(source) for source in sources]
        first = torch.cat([s if o < 0 else target for s, o in zip(sources, offsets)])
        second = torch.cat([target if o < 0 else s for s, o in zip(sources, offsets)])
        out = self.pose(first, second)
        n = len(sources)
        poses = [
            pose_from_axis_angle(axis_angle, translation, invert=offset < 0)
            for axis_angle, translation, offset in zip(
                out.axis_angle.chunk(n), out.translation.chunk(n), offsets
            )
        ]
        return poses, list(out.K.chunk(n))

    def forward(self, batch: Batch, registrations: dict | None = None) -> SfMOutput:
        """Depth, motion, K and warped sources for a batch (the main step's forward)."""
        disparities, depths = self.predict_depth(batch.frames_aug[:, 0])
        out = SfMOutput(disparities=disparities, depths=depths)
        offsets = self.frame_ids[1:]
        poses, K_preds = self.predict_motions(
            batch.frames_aug[:, 0],
            [batch.frames_aug[:, i] for i in range(1, len(self.frame_ids))],
            offsets,
        )
        for i, (offset, T, K_pred) in enumerate(zip(offsets, poses, K_preds), start=1):
            K = K_pred if self.intrinsics == "predicted" else batch.K[:, 0]
            out.poses[offset] = T
            # geometry in float32 even under bf16 autocast: bf16 pixel coordinates are off by
            # up to a pixel past coordinate 256
            with torch.autocast(batch.frames.device.type, enabled=False):
                for s, depth in enumerate(depths):
                    warped, valid = warp_image(
                        batch.frames[:, i].float(), depth, T.float(), K.float()
                    )
                    out.warped[(offset, s)] = warped
                    out.extras[("valid", offset, s)] = valid
        out.K_pred = torch.stack(K_preds).mean(0)
        out.K = out.K_pred if self.intrinsics == "predicted" else batch.K[:, 0]
        return out

    # ----------------------------------------------------------------------------- losses
    def photometric(self, pred: Tensor, target: Tensor) -> Tensor:
        """:func:`photometric_error` with this run's alpha, recomputed in backward if asked."""
        alpha = self.loss_cfg.ssim_alpha
        if (
            self.recompute_photometric
            and torch.is_grad_enabled()
            and (pred.requires_grad or target.requires_grad)
        ):
            return activation_checkpoint(
                photometric_error, pred, target, alpha, use_reentrant=False
            )
        return photometric_error(pred, target, alpha)

    def run_flow(self, batch: Batch) -> dict[int, AppearanceFlowOutput]:
        """The appearance-flow branch for every source frame, in one batched call (see
        :meth:`predict_motions`)."""
        sources = range(1, len(self.frame_ids))
        n = len(sources)

        def pairs(frames: Tensor) -> tuple[Tensor, Tensor]:
            target = frames[:, 0].repeat(n, 1, 1, 1)
            return self.net_input(target), self.net_input(
                torch.cat([frames[:, i] for i in sources])
            )

        out = self.flow(*pairs(batch.frames), *pairs(batch.frames_aug))
        return dict(zip(self.frame_ids[1:], out.chunk(n)))

    def flow_loss(self, batch: Batch, flow_out: dict[int, AppearanceFlowOutput]) -> Tensor:
        """AF-SfMLearner's position objective: registrations vs the (detached) refined target."""
        target = batch.frames[:, 0]
        total = target.new_zeros(())
        num_scales = self.flow.num_scales
        for s in range(num_scales):
            image_s = F.interpolate(target, scale_factor=0.5**s, mode="area") if s else target
            for out in flow_out.values():
                error = self.photometric(out.registrations[s], out.refined[s].detach())
                total = total + masked_mean(error, out.visibility) / len(flow_out)
                total = total + self.loss_cfg.position_smoothness * (
                    flow_smoothness(out.flows[s], image_s) / len(flow_out) / 2**s
                )
        return total / num_scales

    def main_loss(
        self, batch: Batch, out: SfMOutput, flow_out: dict[int, AppearanceFlowOutput] | None
    ) -> dict[str, Tensor]:
        """The depth / pose(-intrinsics) / transform objective averaged over scales, by term."""
        cfg = self.loss_cfg
        target = batch.frames[:, 0]
        sources = list(enumerate(self.frame_ids[1:], start=1))
        num_scales = len(out.depths)
        sums = {"photometric": 0.0, "disparity_smoothness": 0.0}
        if flow_out is not None:
            sums |= {"transform_constraint": 0.0, "transform_smoothness": 0.0}
            for out_f in flow_out.values():
                # L_ax against the finest registration, L_rs per scale (AF-SfMLearner)
                for s in range(num_scales):
                    sums["transform_constraint"] += transform_constraint(
                        out_f.refined[s], out_f.registrations[0], out_f.visibility
                    ) / len(sources)
                    sums["transform_smoothness"] += residual_smoothness(
                        out_f.transforms[s], target, out_f.registrations[s], out_f.visibility
                    ) / len(sources)
        # the unwarped sources' errors are the same at every scale (all at full resolution)
        identity_errors = (
            [self.photometric(batch.frames[:, i], target) for i, _ in sources]
            if cfg.automask
            else []
        )
        for s in range(num_scales):
            errors, masks = [], []
            for _, offset in sources:
                reference, mask = target, None
                if flow_out is not None:
                    reference, mask = flow_out[offset].refined[s], flow_out[offset].visibility
                errors.append(self.photometric(out.warped[(offset, s)], reference))
                masks.append(mask)
            if cfg.min_reprojection or cfg.automask:
                error, automask = min_reprojection(errors, identity_errors or None)
                sums["photometric"] += masked_mean(error, automask if cfg.automask else None)
            else:
                sums["photometric"] += sum(masked_mean(e, m) for e, m in zip(errors, masks)) / len(
                    errors
                )
            disp = out.disparities[s]
            image_s = F.interpolate(target, size=disp.shape[-2:], mode="area")
            sums["disparity_smoothness"] += edge_aware_smoothness(disp, image_s) / 2**s
        terms = {k: v / num_scales for k, v in sums.items()}
        weights = {
            "photometric": 1.0,
            "disparity_smoothness": cfg.disparity_smoothness,
            "transform_constraint": cfg.transform_constraint,
            "transform_smoothness": cfg.transform_smoothness,
        }
        terms["loss"] = sum(weights[k] * v for k, v in terms.items())
        return terms

    # ---------------------------------------------------------------------- Lightning hooks
    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        # the previous step's tensors were for the callbacks of its batch end: free them first
        self.last_train_output = None
        b = Batch.from_dict(batch)
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        out = self(b)
        flow_out = self.run_flow(b) if self.flow is not None else None
        terms = self.main_loss(b, out, flow_out)
        loss = terms["loss"]
        step = (batch_idx + 1) % self.accumulate_grad_batches == 0 or self.trainer.is_last_batch
        if flow_out is not None:
            terms["flow"] = self.flow_loss(b, flow_out)
            # the two objectives share no parameter (the transform net sees the registration
            # detached), so one forward serves both optimiser steps
            if self.alternating:
                self._step(optimizers[1], terms["flow"], "flow", step)
            else:
                loss = loss + terms["flow"]
        self._step(optimizers[0], loss, "main", step)
        bs = b.frames.shape[0]
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items() if k != "loss"},
            prog_bar=True,
            batch_size=bs,
        )
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=bs)
        if self.intrinsics == "predicted":
            self._log_intrinsics("train", out.K_pred, b)
        self.last_train_output = (b, out, flow_out)
        return loss.detach()

    def _step(self, optimizer, loss: Tensor, name: str, step: bool = True) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite {name} loss {loss.item()} at step {self.global_step}; "
                "lower the learning rate or check the input data"
            )
        self.manual_backward(loss / self.accumulate_grad_batches)
        if step:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)

    def on_train_epoch_end(self) -> None:
        schedulers = self.lr_schedulers()
        if schedulers is None:
            return
        for scheduler in schedulers if isinstance(schedulers, list) else [schedulers]:
            scheduler.step()

    def _log_intrinsics(self, stage: str, K: Tensor, b: Batch) -> None:
        bs = K.shape[0]
        predicted = intrinsics_parameters(K.detach()).mean(0)
        true = intrinsics_parameters(b.K[:, 0]).mean(0)
        for i, name in enumerate(INTRINSICS_COLUMNS):
            self.log(f"{stage}/K_{name}", predicted[i], batch_size=bs)
            self.log(f"{stage}/K_{name}_gt", true[i], batch_size=bs)

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "test")

    def _eval_step(self, batch: dict, stage: str) -> dict:
        b = Batch.from_dict(batch)
        b.frames_aug = b.frames
        out = self(b)
        flow_out = self.run_flow(b) if self.flow is not None else None
        terms = self.main_loss(b, out, flow_out)
        bs = b.frames.shape[0]
        self.log(f"{stage}/loss", terms["loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        self.log(f"{stage}/photometric", terms["photometric"], batch_size=bs, sync_dist=True)
        return {"batch": b, "output": out, "flow": flow_out}

    def _param_groups(self, params: list[nn.Parameter]) -> list[dict]:
        """``params`` grouped by their learning-rate multiplier (see ``lr_multipliers``)."""
        names = {id(p): name for name, p in self.named_parameters()}
        groups: dict[float, list[nn.Parameter]] = {}
        for p in params:
            matches = [k for k in self.lr_multipliers if _under(names[id(p)], k)]
            factor = self.lr_multipliers[max(matches, key=len)] if matches else 1.0
            groups.setdefault(float(factor), []).append(p)
        return [{"params": ps, "lr_multiplier": f} for f, ps in groups.items()]

    def _optimizer(self, factory: Callable, params: list[nn.Parameter]) -> torch.optim.Optimizer:
        optimizer = factory(self._param_groups(params))
        for group in optimizer.param_groups:
            group["lr"] *= group["lr_multiplier"]
        return optimizer

    def configure_optimizers(self):
        trainable = [p for p in self.parameters() if p.requires_grad]
        if self.flow is not None and self.alternating:
            position = {id(p) for p in self.flow.position.parameters() if p.requires_grad}
            main = [p for p in trainable if id(p) not in position]
            flow = [p for p in trainable if id(p) in position]
            optimizers = [
                self._optimizer(self.optimizer_factory, main),
                self._optimizer(self.flow_optimizer_factory, flow),
            ]
        else:
            optimizers = [self._optimizer(self.optimizer_factory, trainable)]
        if self.scheduler_factory is None:
            return optimizers
        return optimizers, [self.scheduler_factory(opt) for opt in optimizers]

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.run_config is not None:
            checkpoint[CONFIG_KEY] = self.run_config
        # the next epoch's shuffle and augmentation draw from torch's generators: restoring
        # them makes a run resumed from an epoch-end checkpoint continue bit for bit
        checkpoint[RNG_KEY] = {
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        states = checkpoint.get(RNG_KEY)
        if states is None:
            return
        torch.set_rng_state(states["torch"])
        if states["cuda"] and len(states["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states["cuda"])


def load_model(ckpt_path: str, map_location="cpu") -> tuple[SfMLitModule, dict]:
    """Rebuild a trained model from a checkpoint alone (it stores the resolved config).

    Returns:
        the model in eval mode and the run's resolved config.
    """
    from hydra.utils import instantiate

    checkpoint = torch.load(ckpt_path, map_location=map_location, weights_only=False)
    if CONFIG_KEY not in checkpoint or "state_dict" not in checkpoint:
        raise ValueError(
            f"{ckpt_path} is not an endosfm3d training checkpoint (no '{CONFIG_KEY}' / 'state_dict')"
        )
    config = checkpoint[CONFIG_KEY]
    model_cfg = OmegaConf.create(config["model"])
    # the state dict holds every weight: skip re-reading pretrained files that may not exist here
    for node in (
        model_cfg.get("depth"),
        model_cfg.get("pose"),
        *(model_cfg.get("flow") or {}).values(),
    ):
        if isinstance(node, DictConfig) and "weights" in node:
            node.weights = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomWeightsWarning)
        model = instantiate(model_cfg, _convert_="partial")
    model.load_state_dict(checkpoint["state_dict"], strict=True)
    model.run_config = config
    return model.eval(), config
