"""``deltaflow train`` on real preprocessed (simulated) logs: dataset, loaders, model, validation, checkpoints."""
import pytest
import torch

from deltaflow.cli.main import main


@pytest.mark.slow
def test_train_command_on_simulated_logs(tmp_path, capsys, simulated_training_data):
    rc = main([
        "train", "--preset", "deltaflow-cpu-small", "--data", str(simulated_training_data),
        "model.num_frames=2", "data.val=train", "data.val_index=flow", "data.num_workers=1", "data.batch_size=1",
        "train.max_epochs=1", f"train.output_dir={tmp_path / 'runs'}", "train.run_name=e2e", "train.progress_bar=false",
    ])
    assert rc == 0
    out = capsys.readouterr().out
    assert "best checkpoint:" in out and "val/dynamic_mean" in out
    ckpt_dir = tmp_path / "runs" / "e2e" / "checkpoints"
    last = torch.load(ckpt_dir / "last.ckpt", weights_only=False)
    from deltaflow.data.dataset import SceneFlowDataset

    assert last["global_step"] == len(SceneFlowDataset(simulated_training_data / "train", 2))  # one epoch, batch 1
    assert last["hyper_parameters"]["config"]["model"]["num_frames"] == 2
    assert any(k.startswith("model.") for k in last["state_dict"])
    # The trainer's checkpoint is what users load, predict with and evaluate.
    import deltaflow

    model = deltaflow.load(ckpt_dir / "last.ckpt", device="cpu")
    assert model.config.num_frames == 2 and not model.training
    weights = {k[len("model."):]: v for k, v in last["state_dict"].items() if k.startswith("model.")}
    assert all(torch.equal(model.state_dict()[k], v) for k, v in weights.items())
