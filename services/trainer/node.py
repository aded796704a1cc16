"""The trainer on the bus: ``train`` starts a run on datasets fetched from the collector, progress
goes out on ``train/progress``, the model is written atomically and versioned, served on
``model/get`` (a version or ``latest``) and announced on ``model/announce``.

``train/finetune`` (online adaptation) fine-tunes a model on the rolling window the optimizer
sends and answers when done (about a second on a CPU): the new version is stored and returned only
if it predicts the window's newest, held-out steps better than the base. It is not announced: the
optimizer that asked swaps it in under its running controller; the other users keep theirs."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

from grasp_stabilizer.services.trainer.core import TrainingDataError, finetune, make_windows, train_model
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import (
    DatasetQuery,
    FinetuneReply,
    FinetuneRequest,
    ModelAnnouncement,
    ModelQuery,
    ModelReply,
    Progress,
    TrainReply,
    TrainRequest,
)
from grasp_stabilizer.shared.model.dataset import DatasetError, Episode, episodes_from_parquet
from grasp_stabilizer.shared.monitor import Monitor
from grasp_stabilizer.shared.runtime.bus import ZenohBus

log = logging.getLogger("grasp.trainer")


class TrainerNode:
    """The trainer's wiring: ``train`` starts one run at a time on a worker thread (datasets fetched
    from the collector first, so that bad data is refused in the reply); ``model/get`` serves the
    versioned artifacts; each new model is announced."""

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.mon = Monitor(cfg.monitor, "trainer")
        self.models = Path(cfg.data_dir) / "models"
        self.models.mkdir(parents=True, exist_ok=True)
        self.busy = threading.Lock()  # held while a run trains
        self.tuning = threading.Lock()  # one fine-tune at a time
        self._torch_cache: tuple[str, object] | None = None  # the last base model, as a torch module
        bus.queryable("train", self.on_train)
        bus.queryable("train/finetune", self.on_finetune)
        bus.queryable("model/get", self.on_model)

    def close(self) -> None:
        self.stop.set()
        self.mon.close()

    def newest(self) -> Path | None:
        # fine-tunes ("<base>+a<n>") are one optimizer's, never "latest" for everyone
        files = sorted((p for p in self.models.glob("*.safetensors") if "+a" not in p.stem), key=lambda p: p.stat().st_mtime_ns)
        return files[-1] if files else None

    def fetch(self, ids: list[str]) -> list[Episode]:
        episodes: list[Episode] = []
        for ds in ids:
            rep = self.bus.query("dataset/get", DatasetQuery(dataset_id=ds), timeout_s=30.0)
            if not rep.ok:
                raise DatasetError(rep.error)
            episodes.extend(episodes_from_parquet(rep.parquet))
        return episodes

    def run(self, req: TrainRequest, run_id: str, episodes: list[Episode], tcfg: Config) -> None:
        from grasp_stabilizer.shared.model.predictive_model import ModelHeader
        from grasp_stabilizer.shared.model.torch_model import save_model

        bus, mon = self.bus, self.mon
        try:

            def progress(epoch: int, epochs: int, tr: float, te: float) -> None:
                bus.publish("train/progress", Progress(job=run_id, done=epoch, total=epochs, train_loss=tr, test_loss=te))

            res = train_model(episodes, tcfg, progress=progress)
            header = ModelHeader.from_config(
                tcfg,
                data_id=",".join(req.dataset_ids),
                version=run_id,
                train_loss=res.train_loss[-1],
                test_loss=res.test_loss[-1],
                hold_test_loss=res.hold_test_loss,
                holding_band=res.holding_band,
                grip_classifier=res.grip_classifier,
                train_curve=list(res.train_loss),
                test_curve=list(res.test_loss),
            )
            save_model(self.models / f"{run_id}.safetensors", res.model, header)  # type: ignore[arg-type]
            log.info(
                "model %s: test L_origin %.4f (no change: %.4f), %.1f s on %s",
                run_id,
                res.test_loss[-1],
                res.hold_test_loss,
                res.seconds,
                res.device,
            )
            if mon.enabled:
                epochs = list(range(1, len(res.train_loss) + 1))
                tr_l, te_l = list(res.train_loss), list(res.test_loss)

                def curves(rr, rec):  # type: ignore[no-untyped-def]
                    # the whole curve at once, on its own timeline (send_columns, not one log per epoch)
                    for name, vals in (("train/L_origin/train", tr_l), ("train/L_origin/test", te_l)):
                        rec.send_columns(
                            name, indexes=[rr.TimeColumn("epoch", sequence=epochs)], columns=rr.Scalars.columns(scalars=vals)
                        )
                    rec.log("events", rr.TextLog(f"trainer: model {run_id}, test L_origin {te_l[-1]:.4f}"))

                mon.submit(curves)
            bus.publish("model/announce", ModelAnnouncement(version=run_id, data_id=header.data_id, test_loss=res.test_loss[-1]))
            bus.publish(
                "train/progress",
                Progress(
                    job=run_id,
                    done=tcfg.train.epochs,
                    total=tcfg.train.epochs,
                    finished=True,
                    train_loss=res.train_loss[-1],
                    test_loss=res.test_loss[-1],
                    result=run_id,
                ),
            )
        except Exception as err:
            log.exception("training %s failed", run_id)
            bus.publish("train/progress", Progress(job=run_id, done=0, total=tcfg.train.epochs, finished=True, error=str(err)))
        finally:
            self.busy.release()

    def on_train(self, req: TrainRequest) -> TrainReply:
        cfg = self.cfg
        train_over = {k: v for k, v in (("seed", req.seed), ("epochs", req.epochs)) if v is not None}
        tcfg = cfg.model_copy(update={"train": cfg.train.model_copy(update=train_over)})
        if req.plan_features is not None:
            tcfg = tcfg.model_copy(update={"model": tcfg.model.model_copy(update={"plan_features": tuple(req.plan_features)})})
        try:
            episodes = self.fetch(req.dataset_ids)
            names = tuple(tcfg.model.plan_features)
            bad = [
                e.meta.get("plan_features")
                for e in episodes
                if names and e.plan is not None and tuple(e.meta.get("plan_features") or ()) != names
            ]
            if bad:
                raise TrainingDataError(f"the datasets recorded plan features {bad[0]}, the model is to take {list(names)}")
            make_windows(episodes, tcfg)  # refuse data too short for one window before starting
        except (DatasetError, TrainingDataError) as err:
            return TrainReply(ok=False, error=str(err))
        if not self.busy.acquire(blocking=False):
            return TrainReply(ok=False, error="a training run is already in progress")
        run_id = f"m-{time.strftime('%Y%m%d-%H%M%S')}-{time.time_ns() % 10**6:06d}"
        threading.Thread(target=self.run, args=(req, run_id, episodes, tcfg), name="train", daemon=True).start()
        return TrainReply(ok=True, run_id=run_id)

    def base_model(self, version: str) -> object:
        """The torch module of a stored version (the last one is kept: it is usually the next base)."""
        from grasp_stabilizer.shared.model.torch_model import load_torch_model

        if self._torch_cache is not None and self._torch_cache[0] == version:
            return self._torch_cache[1]
        path = self.models / f"{version}.safetensors"
        if "/" in version or not path.exists():
            raise FileNotFoundError(f"no model {version!r}")
        model, _ = load_torch_model(path.read_bytes(), self.cfg)
        self._torch_cache = (version, model)
        return model

    def calibration_of(self, version: str) -> dict[str, Any]:
        """The grip forecast's calibration a stored model carries (``ModelHeader.holding_band`` and
        ``grip_classifier``), as header fields."""
        from grasp_stabilizer.shared.model.predictive_model import read_artifact

        header, _ = read_artifact((self.models / f"{version}.safetensors").read_bytes(), self.cfg)
        return {"holding_band": header.holding_band, "grip_classifier": header.grip_classifier}

    def prune_finetunes(self, keep: int = 50) -> None:
        """Fine-tunes pile up (one every few seconds of stabilizing): keep the newest ``keep``."""
        tuned = sorted(self.models.glob("*+a*.safetensors"), key=lambda p: p.stat().st_mtime_ns)
        for p in tuned[:-keep]:
            p.unlink(missing_ok=True)

    def on_finetune(self, req: FinetuneRequest) -> FinetuneReply:
        import numpy as np

        from grasp_stabilizer.shared.model.predictive_model import ModelHeader
        from grasp_stabilizer.shared.model.torch_model import save_model

        cfg = self.cfg
        with self.tuning:
            try:
                base = self.base_model(req.base_version)
                ep = Episode(np.asarray(req.s, np.float64), np.asarray(req.i, np.float64), np.asarray(req.u, np.float64), {})
                dims = (ep.s.shape[1], ep.i.shape[1], ep.u.shape[1])
                want = (cfg.hand.contact_dim, cfg.hand.control_dim, cfg.hand.n_muscles)
                if dims != want or not (len(ep.s) == len(ep.i) == len(ep.u)):
                    raise TrainingDataError(
                        f"window has dims (s, i, u) = {dims} over {len(ep.s)}/{len(ep.i)}/{len(ep.u)} rows; config wants {want}"
                    )
                if not (np.all(np.isfinite(ep.s)) and np.all(np.isfinite(ep.i)) and np.all(np.isfinite(ep.u))):
                    raise TrainingDataError("window holds non-finite values")
                res = finetune(base, ep, cfg, seed=req.seed, holdout_steps=req.holdout_steps)
            except (FileNotFoundError, TrainingDataError, ValueError) as err:
                return FinetuneReply(ok=False, error=str(err))
            version, artifact = "", b""
            if res.accepted:
                version = f"{req.base_version.split('+')[0]}+a{time.time_ns() % 10**9:09d}"
                header = ModelHeader.from_config(
                    cfg,
                    data_id=f"finetune:{req.base_version}:{len(ep)} steps",
                    version=version,
                    test_loss=res.new_error,
                    # the grip forecast's calibration is the base's: a window of steps is no recording of the task
                    **self.calibration_of(req.base_version),
                )
                path = save_model(self.models / f"{version}.safetensors", res.model, header)  # type: ignore[arg-type]
                self._torch_cache = (version, res.model)
                artifact = path.read_bytes()
                self.prune_finetunes()
            log.info(
                "fine-tune of %s on %d steps: held-out L_origin %.5f -> %.5f, %s (%.2f s)",
                req.base_version,
                len(ep),
                res.base_error,
                res.new_error,
                f"kept as {version}" if res.accepted else "refused",
                res.seconds,
            )
            return FinetuneReply(
                ok=True,
                accepted=res.accepted,
                version=version,
                artifact=artifact,
                seconds=res.seconds,
                base_error=res.base_error,
                new_error=res.new_error if np.isfinite(res.new_error) else None,
            )

    def on_model(self, q: ModelQuery) -> ModelReply:
        path = self.newest() if q.version == "latest" else self.models / f"{q.version}.safetensors"
        if path is None or not path.exists() or "/" in q.version:
            return ModelReply(ok=False, error=f"no model {q.version!r}")
        return ModelReply(ok=True, version=path.stem, artifact=path.read_bytes())


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return TrainerNode(bus, cfg, stop).close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "The trainer: trains the predictive model on recorded search data")
    # the probe asks for a version that cannot exist (versions are m-<time>): a one-line refusal,
    # where "latest" would send the whole model every probe
    run_service("trainer", start, cfg, probe=("model/get", ModelQuery(version="no-such-version")))
