"""The trainer on the bus: ``train`` starts a run on datasets fetched from the collector, progress
goes out on ``train/progress``, the model is written atomically and versioned, served on
``model/get`` (a version or ``latest``) and announced on ``model/announce``."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

from grasp_stabilizer.shared.bus import ZenohBus
from grasp_stabilizer.shared.config import Config
from grasp_stabilizer.shared.monitor import Monitor
from grasp_stabilizer.shared.msgs import DatasetQuery, ModelAnnouncement, ModelQuery, ModelReply, Progress, TrainReply, TrainRequest
from grasp_stabilizer.shared.dataset import DatasetError, Episode, episodes_from_parquet
from grasp_stabilizer.services.trainer.core import TrainingDataError, make_windows, train_model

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
        bus.queryable("train", self.on_train)
        bus.queryable("model/get", self.on_model)

    def close(self) -> None:
        self.stop.set()
        self.mon.close()

    def newest(self) -> Path | None:
        files = sorted(self.models.glob("*.safetensors"), key=lambda p: p.stat().st_mtime_ns)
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
        from grasp_stabilizer.shared.predictive_model import ModelHeader
        from grasp_stabilizer.shared.torch_model import save_model

        bus, mon = self.bus, self.mon
        try:
            def progress(epoch: int, epochs: int, tr: float, te: float) -> None:
                bus.publish("train/progress", Progress(job=run_id, done=epoch, total=epochs, train_loss=tr, test_loss=te))

            res = train_model(episodes, tcfg, progress=progress)
            header = ModelHeader.from_config(
                tcfg, data_id=",".join(req.dataset_ids), version=run_id, train_loss=res.train_loss[-1], test_loss=res.test_loss[-1],
                hold_test_loss=res.hold_test_loss, train_curve=list(res.train_loss), test_curve=list(res.test_loss),
            )
            save_model(self.models / f"{run_id}.safetensors", res.model, header)  # type: ignore[arg-type]
            log.info("model %s: test L_origin %.4f (no change: %.4f), %.1f s on %s", run_id, res.test_loss[-1], res.hold_test_loss, res.seconds, res.device)
            if mon.enabled:
                epochs = list(range(1, len(res.train_loss) + 1))
                tr_l, te_l = list(res.train_loss), list(res.test_loss)

                def curves(rr, rec):  # type: ignore[no-untyped-def]
                    # the whole curve at once, on its own timeline (send_columns, not one log per epoch)
                    for name, vals in (("train/L_origin/train", tr_l), ("train/L_origin/test", te_l)):
                        rec.send_columns(name, indexes=[rr.TimeColumn("epoch", sequence=epochs)], columns=rr.Scalars.columns(scalars=vals))
                    rec.log("events", rr.TextLog(f"trainer: model {run_id}, test L_origin {te_l[-1]:.4f}"))

                mon.submit(curves)
            bus.publish("model/announce", ModelAnnouncement(version=run_id, data_id=header.data_id, test_loss=res.test_loss[-1]))
            bus.publish("train/progress", Progress(job=run_id, done=tcfg.train.epochs, total=tcfg.train.epochs, finished=True,
                                                   train_loss=res.train_loss[-1], test_loss=res.test_loss[-1], result=run_id))
        except Exception as err:
            log.exception("training %s failed", run_id)
            bus.publish("train/progress", Progress(job=run_id, done=0, total=tcfg.train.epochs, finished=True, error=str(err)))
        finally:
            self.busy.release()

    def on_train(self, req: TrainRequest) -> TrainReply:
        cfg = self.cfg
        train_over = {k: v for k, v in (("seed", req.seed), ("epochs", req.epochs)) if v is not None}
        tcfg = cfg.model_copy(update={"train": cfg.train.model_copy(update=train_over)})
        try:
            episodes = self.fetch(req.dataset_ids)
            make_windows(episodes, tcfg)  # refuse data too short for one window before starting
        except (DatasetError, TrainingDataError) as err:
            return TrainReply(ok=False, error=str(err))
        if not self.busy.acquire(blocking=False):
            return TrainReply(ok=False, error="a training run is already in progress")
        run_id = f"m-{time.strftime('%Y%m%d-%H%M%S')}-{time.time_ns() % 10**6:06d}"
        threading.Thread(target=self.run, args=(req, run_id, episodes, tcfg), name="train", daemon=True).start()
        return TrainReply(ok=True, run_id=run_id)

    def on_model(self, q: ModelQuery) -> ModelReply:
        path = self.newest() if q.version == "latest" else self.models / f"{q.version}.safetensors"
        if path is None or not path.exists() or "/" in q.version:
            return ModelReply(ok=False, error=f"no model {q.version!r}")
        return ModelReply(ok=True, version=path.stem, artifact=path.read_bytes())


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return TrainerNode(bus, cfg, stop).close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.service import parse_config, run_service

    cfg = parse_config(argv, "The trainer: trains the predictive model on recorded search data")
    run_service("trainer", start, cfg)
