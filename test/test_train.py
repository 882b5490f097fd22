"""Training: each mode learns on a tiny synthetic set; checkpoints reload; resume repeats."""

import json
import os
import subprocess
import sys

from conftest import REPO, tiny_config
import numpy as np
from pedmtl_ros.checkpoint import load_checkpoint, save_checkpoint
from pedmtl_ros.data.frames import VideoTargets
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.model.box_coding import encode_targets
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.train import (_targets, assignment_order, clip_frames, learning_rate, rank_share,
                              stale_epochs, tap_keys, train, TrainConfig, WeightAverage)
import pytest
import torch


@pytest.fixture(scope='module')
def tiny_set(tmp_path_factory):
    base = tmp_path_factory.mktemp('train')
    root = base / 'mini'
    generate(root, SynthConfig(videos=6, seconds=4.0, width=192, height=128, seed=11,
                               pedestrians=(4, 6)))
    torch.manual_seed(0)
    init = base / 'tiny.safetensors'
    save_checkpoint(init, MultitaskNet(tiny_config()), fps=10.0)
    return root, init, base / 'cache'


def _run(tiny_set, tmp_path, name, head_from=None, **overrides):
    root, init, cache = tiny_set
    values = {'mode': 'detector', 'epochs': 4, 'batch_size': 4, 'lr': 3e-3,
              'steps_per_epoch': 6, 'val_samples': 8, 'cache_dir': str(cache), 'patience': 10}
    values.update(overrides)
    logs = []
    result = train(root, tmp_path / name, TrainConfig(**values), init=str(init),
                   log=logs.append, head_from=head_from)
    return result, load_checkpoint(tmp_path / name / 'last.safetensors'), logs


@pytest.mark.parametrize('mode', ['detector', 'auxiliary', 'multitask'])
def test_train_loss_falls(tiny_set, tmp_path, mode):
    overrides = {'mode': mode}
    if mode == 'multitask':
        overrides.update(epochs=3, batch_size=2, steps_per_epoch=4, val_samples=4)
    result, last, logs = _run(tiny_set, tmp_path, mode, **overrides)
    history = last['extra']['history']
    assert history[-1]['train_loss'] < history[0]['train_loss']
    epoch_lines = [x for x in logs if x.startswith('epoch ')]
    assert result['epochs_run'] == len(history) == len(epoch_lines)
    for name in ('best.safetensors', 'last.safetensors', 'metrics.csv', 'curves.png',
                 'run.json'):
        assert (tmp_path / mode / name).is_file()


def test_train_amp_on_the_cpu_learns_in_bfloat16_and_records_it(tiny_set, tmp_path):
    _, amp, _ = _run(tiny_set, tmp_path, 'amp', amp=True, epochs=3)
    _, fp32, _ = _run(tiny_set, tmp_path, 'fp32', epochs=3)
    history = amp['extra']['history']
    assert history[-1]['train_loss'] < history[0]['train_loss']
    assert amp['extra']['train_config']['amp'] is True
    assert fp32['extra']['train_config']['amp'] is False
    # the same batches, other arithmetic: autocast did run
    assert history != fp32['extra']['history']


def test_train_amp_warns_on_a_cpu_that_emulates_bfloat16(tiny_set, tmp_path, monkeypatch):
    from pedmtl_ros.model import onednn
    warned = {}
    for native in (False, True):
        monkeypatch.setattr(onednn, 'bf16_native', lambda: native)
        _, _, logs = _run(tiny_set, tmp_path, f'amp-{native}', amp=True, epochs=1,
                          steps_per_epoch=1, val_samples=2)
        warned[native] = [line for line in logs if line.startswith('warning: --amp')]
    assert warned == {False: ['warning: --amp on a CPU without AMX or AVX-512 BF16: bfloat16 '
                              'is emulated here and slower than float32'], True: []}


def test_train_auxiliary_keeps_detector_frozen(tiny_set, tmp_path):
    _, init, _ = tiny_set
    _, last, logs = _run(tiny_set, tmp_path, 'aux', mode='auxiliary', epochs=2)
    assert [x for x in logs if x.startswith('taps: ')][0].endswith(
        f' GB in an unnamed file under {tiny_set[2]}')
    before = load_checkpoint(init)['model'].state_dict()
    after = last['model'].state_dict()
    for key in before:
        if key.startswith('detector.'):
            assert torch.equal(before[key], after[key]), key
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith('intent.'))
    # the taps' file had no name: the cache holds the frames alone
    assert {p.suffix for p in tiny_set[2].iterdir()} == {'.npy'}


def _detector_layer(key):
    """Give a state-dict key's Darknet layer index, or ``None`` outside the detector's."""
    return int(key.split('.')[3]) if key.startswith('detector.net.layers.') else None


def test_train_freeze_trunk_trains_only_the_layers_after_the_tap(tiny_set, tmp_path):
    _, init, _ = tiny_set
    _, last, _ = _run(tiny_set, tmp_path, 'frozen', freeze_trunk=True)
    history = last['extra']['history']
    assert history[-1]['train_loss'] < history[0]['train_loss']
    assert last['extra']['train_config']['freeze_trunk'] is True
    start = load_checkpoint(init)['model']
    split = start.detector.split
    before, after = start.state_dict(), last['model'].state_dict()
    # the trunk (batch-norm statistics too) and the head: the tapped maps the head reads
    kept = [k for k in before if k.startswith('intent.') or
            (_detector_layer(k) is not None and _detector_layer(k) < split)]
    assert any('running_mean' in k for k in kept)
    for key in kept:
        assert torch.equal(before[key], after[key]), key
    rest = [k for k in before if _detector_layer(k) is not None and _detector_layer(k) >= split]
    assert any(not torch.equal(before[k], after[k]) for k in rest)


def test_train_freeze_trunk_needs_a_trained_detector(tiny_set, tmp_path):
    root, _, _ = tiny_set
    with pytest.raises(ValueError, match='freeze_trunk keeps a trained trunk: pass --init CK'):
        train(root, tmp_path / 'x', TrainConfig(mode='detector', freeze_trunk=True))


@pytest.mark.parametrize('change', [{'lstm_hidden': (4, 4, 4)}, {'fresh_head': True},
                                    {'anchor_assignment': 'free'}, {'head_from': 'init'}])
def test_train_freeze_trunk_refuses_to_change_the_head(tiny_set, tmp_path, change):
    root, init, _ = tiny_set
    head_from = str(init) if change.pop('head_from', None) else None
    config = TrainConfig(mode='detector', freeze_trunk=True, **change)
    with pytest.raises(ValueError, match="freeze_trunk keeps .*'s head as it was trained"):
        train(root, tmp_path / 'x', config, init=str(init), head_from=head_from)
    assert not (tmp_path / 'x').exists()  # a refused run leaves no run directory


def test_train_checkpoint_reloads_identically(tiny_set, tmp_path):
    _run(tiny_set, tmp_path, 'ck', epochs=1)
    a = load_checkpoint(tmp_path / 'ck' / 'last.safetensors')['model']
    b = load_checkpoint(tmp_path / 'ck' / 'last.safetensors')['model']
    clips = torch.rand(1, 4, 3, 64, 96)
    with torch.no_grad():
        for x, y in zip(a(clips), b(clips)):
            assert torch.equal(x, y)


@pytest.mark.parametrize('ema,freeze_trunk', [(0.0, False), (0.9, False), (0.0, True)])
def test_train_resume_repeats_uninterrupted_run(tiny_set, tmp_path, ema, freeze_trunk):
    _, full, _ = _run(tiny_set, tmp_path, 'full', epochs=3, schedule='cosine', ema=ema,
                      freeze_trunk=freeze_trunk)

    def killed_after_epoch_2(line):
        if line.startswith('epoch 2:'):
            raise KeyboardInterrupt  # as if the run died during epoch 3

    root, init, cache = tiny_set
    config = TrainConfig(mode='detector', epochs=3, batch_size=4, lr=3e-3, steps_per_epoch=6,
                         val_samples=8, cache_dir=str(cache), patience=10, schedule='cosine',
                         ema=ema, freeze_trunk=freeze_trunk)
    with pytest.raises(KeyboardInterrupt):
        train(root, tmp_path / 'part', config, init=str(init), log=killed_after_epoch_2)
    assert load_checkpoint(tmp_path / 'part' / 'last.safetensors')['extra']['epoch'] == 1
    train(root, tmp_path / 'part', TrainConfig(mode='detector'),
          resume=str(tmp_path / 'part' / 'last.safetensors'), log=lambda _: None)
    resumed = load_checkpoint(tmp_path / 'part' / 'last.safetensors')
    assert resumed['extra']['epoch'] == full['extra']['epoch'] == 2
    assert resumed['extra']['history'] == full['extra']['history']
    csv_text = (tmp_path / 'full' / 'metrics.csv').read_text()
    assert csv_text.startswith('epoch,train_loss,val_loss,lr\n')
    assert (tmp_path / 'part' / 'metrics.csv').read_text() == csv_text
    for key, value in full['model'].state_dict().items():
        torch.testing.assert_close(resumed['model'].state_dict()[key], value, rtol=0, atol=0,
                                   msg=key)
    averaged = sorted(k for k in full['tensors'] if k.startswith('ema.'))
    assert bool(averaged) == bool(ema)
    assert averaged == sorted(k for k in resumed['tensors'] if k.startswith('ema.'))
    for key in averaged:
        torch.testing.assert_close(resumed['tensors'][key], full['tensors'][key], rtol=0,
                                   atol=0, msg=key)


def test_train_resume_with_epochs_extends_a_finished_run_as_one_longer_run(tiny_set, tmp_path):
    _, full, _ = _run(tiny_set, tmp_path, 'full', epochs=3)
    _, short, _ = _run(tiny_set, tmp_path, 'short', epochs=2)
    assert short['extra']['epoch'] == 1
    last = str(tmp_path / 'short' / 'last.safetensors')
    with pytest.raises(ValueError, match='the run has done 2 epochs; epochs must exceed that'):
        train(tiny_set[0], tmp_path / 'short', TrainConfig(mode='detector'), resume=last, epochs=2)
    train(tiny_set[0], tmp_path / 'short', TrainConfig(mode='detector'), resume=last, epochs=3,
          log=lambda _: None)
    longer = load_checkpoint(tmp_path / 'short' / 'last.safetensors')
    assert longer['extra']['train_config']['epochs'] == 3
    assert longer['extra']['history'] == full['extra']['history']
    for key, value in full['model'].state_dict().items():
        torch.testing.assert_close(longer['model'].state_dict()[key], value, rtol=0, atol=0,
                                   msg=key)


def test_train_resume_with_epochs_refuses_a_cosine_run_and_a_new_run(tiny_set, tmp_path):
    _run(tiny_set, tmp_path, 'cos', epochs=1, schedule='cosine')
    with pytest.raises(ValueError, match='a cosine schedule decays over its 1 epochs'):
        train(tiny_set[0], tmp_path / 'cos', TrainConfig(mode='detector'),
              resume=str(tmp_path / 'cos' / 'last.safetensors'), epochs=2)
    with pytest.raises(ValueError, match='epochs overrides a resumed run'):
        train(tiny_set[0], tmp_path / 'new', TrainConfig(mode='detector'), epochs=2)


def test_stale_epochs_counts_since_the_last_improvement():
    assert stale_epochs([]) == 0
    losses = [0.5, 0.4, 0.45, 0.4]  # a tie is no improvement, as in the loop
    assert stale_epochs([{'val_loss': v} for v in losses]) == 2
    assert stale_epochs([{'val_loss': v} for v in losses + [0.3]]) == 0


def test_train_resume_counts_patience_on_and_will_not_extend_an_early_stop(tiny_set, tmp_path):
    _run(tiny_set, tmp_path, 'run', epochs=2)
    last = tmp_path / 'run' / 'last.safetensors'
    loaded = load_checkpoint(last)
    extra = loaded['extra']
    # as if epoch 2 had not improved and patience 1 had stopped a 3-epoch run there
    extra['history'][1]['val_loss'] = extra['history'][0]['val_loss'] + 1.0
    extra['train_config'].update(patience=1, epochs=3)
    save_checkpoint(last, loaded['model'], loaded['fps'], extra, loaded['tensors'])
    with pytest.raises(ValueError, match=r'the run stopped early after 2 epochs \(no '
                                         r'validation improvement in 1\)'):
        train(tiny_set[0], tmp_path / 'run', TrainConfig(mode='detector'), resume=str(last),
              epochs=4)
    logs = []
    result = train(tiny_set[0], tmp_path / 'run', TrainConfig(mode='detector'),
                   resume=str(last), log=logs.append)
    assert result['epochs_run'] == 2
    assert logs == ['nothing to train: the run stopped early after 2 epochs (no validation '
                    'improvement in 1)']


def test_train_resume_of_a_finished_auxiliary_run_taps_nothing(tiny_set, tmp_path):
    _run(tiny_set, tmp_path, 'aux', mode='auxiliary', epochs=1)
    last = tmp_path / 'aux' / 'last.safetensors'
    before = last.read_bytes()
    logs = []
    result = train(tiny_set[0], tmp_path / 'aux', TrainConfig(mode='auxiliary'),
                   resume=str(last), log=logs.append)
    assert result['epochs_run'] == 1
    assert logs == ['nothing to train: the run has done its epochs (1 of 1)']  # no taps: line
    assert last.read_bytes() == before


def test_weight_average_warms_up_then_keeps_its_decay():
    module = torch.nn.Linear(2, 1)
    with torch.no_grad():
        module.weight.fill_(1.0)
    average = WeightAverage(module, decay=0.3)
    expected = 1.0
    for step in range(4):
        keep = min(0.3, (1 + step) / (10 + step))
        assert average.rate() == pytest.approx(keep)
        with torch.no_grad():
            module.weight.add_(2.0)
        average.update(module)
        expected = keep * expected + (1 - keep) * module.weight[0, 0].item()
        torch.testing.assert_close(average.shadow['weight'], torch.full((1, 2), expected))
    assert average.updates == 4 and average.rate() == 0.3  # capped from the fourth


def test_weight_average_swap_twice_restores_both():
    module = torch.nn.BatchNorm1d(3)
    average = WeightAverage(module, decay=0.9)
    with torch.no_grad():
        module.weight.fill_(2.0)
        module.running_mean.fill_(5.0)
    trained = {k: v.clone() for k, v in module.state_dict().items()}
    shadow = {k: v.clone() for k, v in average.shadow.items()}
    assert 'num_batches_tracked' not in shadow  # an integer buffer is not averaged
    average.swap(module)
    assert torch.equal(module.weight, shadow['weight'])
    assert torch.equal(module.running_mean, shadow['running_mean'])
    assert torch.equal(average.shadow['weight'], trained['weight'])
    average.swap(module)
    for key, value in module.state_dict().items():
        assert torch.equal(value, trained[key]), key
    for key, value in average.shadow.items():
        assert torch.equal(value, shadow[key]), key


@pytest.mark.parametrize('mode', ['detector', 'auxiliary'])
def test_train_ema_keeps_the_average_as_best_and_the_trained_weights_as_last(tiny_set,
                                                                             tmp_path, mode):
    _, last, _ = _run(tiny_set, tmp_path, f'ema-{mode}', mode=mode, epochs=1, ema=0.9)
    best = load_checkpoint(tmp_path / f'ema-{mode}' / 'best.safetensors')
    module = {'detector': 'detector.', 'auxiliary': 'intent.'}[mode]
    trained, kept = last['model'].state_dict(), best['model'].state_dict()
    averaged = {k[len('ema.'):]: v for k, v in last['tensors'].items() if k.startswith('ema.')}
    assert last['extra']['ema_updates'] == 6  # one per step
    assert averaged and all(module + key in trained for key in averaged)
    for key, value in averaged.items():
        assert torch.equal(kept[module + key], value), key
    assert any(not torch.equal(trained[module + k], v) for k, v in averaged.items())
    for key, value in trained.items():  # the frozen or untrained rest is the same in both
        if not key.startswith(module):
            assert torch.equal(kept[key], value), key


def test_train_auxiliary_builds_requested_head(tiny_set, tmp_path):
    _, init, _ = tiny_set
    _, last, _ = _run(tiny_set, tmp_path, 'head', mode='auxiliary', epochs=1,
                      lstm_hidden=[8, 4], lstm_kernel=1, intent_pool=2)
    assert last['model'].config.lstm_hidden == (8, 4)
    assert last['model'].config.lstm_kernel == 1
    assert last['model'].config.intent_pool == last['model'].intent.pool == 2
    before = load_checkpoint(init)['model'].detector.state_dict()
    for key, value in last['model'].detector.state_dict().items():
        assert torch.equal(before[key], value), key


@pytest.mark.parametrize('mode', ['auxiliary', 'multitask'])
def test_train_lstm_motion_learns_and_is_recorded(tiny_set, tmp_path, mode):
    overrides = {'mode': mode, 'lstm_motion': True, 'epochs': 3}
    if mode == 'multitask':
        overrides.update(batch_size=2, steps_per_epoch=4, val_samples=4)
    _, last, logs = _run(tiny_set, tmp_path, mode, **overrides)
    model = last['model']
    assert model.config.lstm_motion and model.intent.motion
    # the first layer takes the tapped map and its change: twice the tap's channels
    assert model.intent.cells[0].input_conv.in_channels == 2 * model.detector.tap_channels
    assert 'head: fresh' in logs
    history = last['extra']['history']
    assert history[-1]['train_loss'] < history[0]['train_loss']


def test_train_lstm_coords_learns_their_weights_and_is_recorded(tiny_set, tmp_path):
    _, last, logs = _run(tiny_set, tmp_path, 'coords', mode='auxiliary', lstm_coords=True,
                         epochs=3)
    model = last['model']
    assert model.config.lstm_coords and model.intent.coords
    assert 'head: fresh' in logs
    # they start at zero: trained, they are not
    assert model.intent.cells[0].coord_conv.weight.abs().sum() > 0
    history = last['extra']['history']
    assert history[-1]['train_loss'] < history[0]['train_loss']


def test_clip_frames_put_the_frame_before_first_with_motion():
    assert clip_frames(20, 2, 3, motion=False) == [16, 18, 20]
    assert clip_frames(20, 2, 3, motion=True) == [14, 16, 18, 20]
    # at the video's start there is none before: the first frame stands in (a zero change)
    assert clip_frames(4, 2, 3, motion=True) == [0, 0, 2, 4]


@pytest.mark.parametrize('kernels,cut', [
    ({'lstm_input_kernel': 1}, {'cells.0.input_conv.weight'}),
    ({'lstm_deep_input_kernel': 1}, {'cells.1.input_conv.weight', 'cells.2.input_conv.weight'}),
])
def test_train_keep_head_starts_a_changed_head_from_the_init_head(tiny_set, tmp_path, kernels,
                                                                  cut):
    _, init, _ = tiny_set
    # a learning rate too small to move the weights: the head is where it started
    _, last, logs = _run(tiny_set, tmp_path, 'keep', mode='auxiliary', epochs=1, lr=1e-12,
                         steps_per_epoch=1, keep_head=True, **kernels)
    head = load_checkpoint(init)['model'].intent.state_dict()
    got = last['model'].intent.state_dict()
    for key, value in kernels.items():
        assert getattr(last['model'].config, key) == value
    assert f'head: {len(got)} of {len(got)} tensors from {init}' in logs
    assert {name for name in got if got[name].shape != head[name].shape} == cut
    for name, tensor in got.items():
        want = head[name]
        if name in cut:
            k = want.shape[-1] // 2
            want = want[..., k:k + 1, k:k + 1]
        torch.testing.assert_close(tensor, want, rtol=0, atol=1e-9, msg=name)


def test_train_head_from_starts_the_head_from_another_checkpoint(tiny_set, tmp_path):
    _, init, _ = tiny_set
    torch.manual_seed(1)  # another head of the same shape as init's
    other = tmp_path / 'other.safetensors'
    save_checkpoint(other, MultitaskNet(tiny_config()), fps=10.0)
    # a learning rate too small to move the weights: the head is where it started
    _, last, logs = _run(tiny_set, tmp_path, 'from', head_from=str(other), mode='auxiliary',
                         epochs=1, lr=1e-12, steps_per_epoch=1)
    got = last['model'].state_dict()
    head = load_checkpoint(other)['model'].intent.state_dict()
    detector = load_checkpoint(init)['model'].detector.state_dict()
    assert f'head: {len(head)} of {len(head)} tensors from {other}' in logs
    for name, tensor in head.items():
        torch.testing.assert_close(got[f'intent.{name}'], tensor, rtol=0, atol=1e-9, msg=name)
    for name, tensor in detector.items():
        assert torch.equal(got[f'detector.{name}'], tensor), name
    assert not torch.equal(got['intent.out.weight'],
                           load_checkpoint(init)['model'].intent.out.weight)


@pytest.mark.parametrize('fresh', [False, True])
def test_train_fresh_head_starts_at_random_where_init_has_the_settings(tiny_set, tmp_path,
                                                                       fresh):
    # the init's head has every setting asked for: it is kept unless fresh_head; lr 1e-12
    # leaves the weights where the run started them
    _, init, _ = tiny_set
    name = f'fresh-{fresh}'
    _, last, logs = _run(tiny_set, tmp_path, name, mode='auxiliary', epochs=1,
                         steps_per_epoch=1, val_samples=2, lr=1e-12,
                         lstm_hidden=load_checkpoint(init)['config'].lstm_hidden,
                         fresh_head=fresh)
    before = load_checkpoint(init)['model'].state_dict()
    after = last['model'].state_dict()
    heads = [k for k in before if k.startswith('intent.') and before[k].is_floating_point()]
    same = [torch.allclose(before[k], after[k], rtol=0, atol=1e-8) for k in heads]
    assert heads and (not any(same) if fresh else all(same))
    assert [x for x in logs if x.startswith('head: ')] == (
        ['head: fresh'] if fresh else
        [f"head: {init}'s, whose settings match (--fresh-head starts one at random)"])
    with pytest.raises(ValueError, match='head_from and fresh_head contradict'):
        _run(tiny_set, tmp_path, 'both', mode='auxiliary', head_from=str(init),
             fresh_head=True)


def test_train_head_from_refuses_a_resumed_run(tiny_set, tmp_path):
    root, init, _ = tiny_set
    with pytest.raises(ValueError, match='head_from'):
        train(root, tmp_path / 'r', TrainConfig(mode='auxiliary'), resume=str(init),
              head_from=str(init), log=lambda _: None)


@pytest.mark.parametrize('mode', ['auxiliary', 'multitask'])
def test_train_flip_windows_mirrors_training_windows_and_records_it(tiny_set, tmp_path, mode):
    small = {'epochs': 2, 'batch_size': 2, 'steps_per_epoch': 4, 'val_samples': 4}
    _, flipped, _ = _run(tiny_set, tmp_path, 'flip', mode=mode, flip_windows=True, **small)
    _, plain, _ = _run(tiny_set, tmp_path, 'plain', mode=mode, **small)
    assert flipped['extra']['train_config']['flip_windows'] is True
    assert plain['extra']['train_config']['flip_windows'] is False
    # the same seed and batches: mirroring is the one difference, so the first epoch's
    # training loss differs
    assert flipped['extra']['history'][0]['train_loss'] != \
        plain['extra']['history'][0]['train_loss']


def test_train_window_stride_samples_other_training_windows(tiny_set, tmp_path):
    small = {'mode': 'auxiliary', 'epochs': 1, 'batch_size': 2, 'steps_per_epoch': 4}
    _, dense, _ = _run(tiny_set, tmp_path, 'dense', window_stride=1, **small)
    _, protocol, _ = _run(tiny_set, tmp_path, 'protocol', **small)
    assert dense['extra']['train_config']['window_stride'] == 1
    # other training windows, the same validation windows (the protocol's)
    assert dense['extra']['history'][0]['train_loss'] != \
        protocol['extra']['history'][0]['train_loss']


def test_train_steps_per_epoch_over_one_pass_says_so(tiny_set, tmp_path):
    _, _, logs = _run(tiny_set, tmp_path, 'cap', mode='auxiliary', epochs=2,
                      steps_per_epoch=10 ** 6)
    said = [x for x in logs if x.startswith('steps_per_epoch')]
    assert len(said) == 1 and 'a cap over one pass' in said[0]
    _, _, quiet = _run(tiny_set, tmp_path, 'under', mode='auxiliary', epochs=1,
                       steps_per_epoch=1)
    assert not [x for x in quiet if x.startswith('steps_per_epoch')]


def test_train_weight_decay_reaches_the_optimizer(tiny_set, tmp_path):
    _, last, _ = _run(tiny_set, tmp_path, 'decay', epochs=1, steps_per_epoch=1,
                      weight_decay=0.05)
    assert [g['weight_decay'] for g in last['extra']['optimizer_groups']] == [0.05]
    assert last['extra']['train_config']['weight_decay'] == 0.05


@pytest.mark.parametrize('mode,frozen', [('detector', False), ('detector', True),
                                         ('auxiliary', False), ('multitask', False)])
def test_train_ddp_ranks_share_uneven_batches_and_rank_0_writes(tiny_set, tmp_path, mode,
                                                                frozen):
    # two CPU ranks (gloo) on 5 batches an epoch: a rank with a step more desynchronised
    # DDP's collectives, and the run failed
    root, init, cache = tiny_set
    out = tmp_path / mode
    command = [sys.executable, '-m', 'torch.distributed.run', '--standalone',
               '--nproc_per_node=2', '-m', 'pedmtl_ros.cli', 'train', str(root), '--mode', mode,
               '--init', str(init), '--out', str(out), '--epochs', '2', '--batch', '2',
               '--steps-per-epoch', '5', '--val-samples', '5', '--lr', '3e-3',
               '--patience', '10', '--cache', str(cache)] + ['--freeze-trunk'] * frozen
    # torchrun's rendezvous files under tmp_path, not /tmp
    env = dict(os.environ, TMPDIR=str(tmp_path))
    run = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count('best validation loss') == 1  # rank 0 alone reports
    last = load_checkpoint(out / 'last.safetensors')
    history = last['extra']['history']
    assert [row['epoch'] for row in history] == [1, 2]
    assert json.loads((out / 'run.json').read_text())['history'] == history
    start = load_checkpoint(init)['model'].state_dict()
    trained = {k for k, v in last['model'].state_dict().items()
               if v.is_floating_point() and not torch.equal(v, start[k])}
    assert trained  # the ranks' steps reached the weights rank 0 saved
    if frozen:  # DDP wrapped the layers after the tap alone
        split = load_checkpoint(init)['model'].detector.split
        assert all(_detector_layer(k) is not None and _detector_layer(k) >= split
                   for k in trained)


def test_rank_share_gives_every_rank_as_many_batches():
    for count in range(8):
        items = list(range(count))
        for world in (1, 2, 3, 4):
            shares = [rank_share(items, rank, world) for rank in range(world)]
            assert len({len(share) for share in shares}) == 1
            assert sorted({i for share in shares for i in share}) == items
            assert len(shares[0]) == -(-count // world)
    assert rank_share([3, 1, 2], 0, 1) == [3, 1, 2]
    # five batches on two ranks: the first runs again, last, on rank 1
    assert rank_share(list('abcde'), 0, 2) == list('ace')
    assert rank_share(list('abcde'), 1, 2) == list('bda')
    with pytest.raises(ValueError, match='rank must lie in'):
        rank_share([1, 2], 2, 2)


def test_tap_keys_mirror_only_training_windows():
    samples = {'train': [(0, 4, 'p', 1), (0, 5, 'p', 1)], 'val': [(1, 2, 'q', 0)]}
    plain = tap_keys(samples, step=2, seq=2, flip_windows=False)
    # windows end at frames 4 and 5 (frames 4, 2 and 5, 3), and at 2 (frames 2, 0)
    assert plain == [('train', 0, 2, False), ('train', 0, 3, False), ('train', 0, 4, False),
                     ('train', 0, 5, False), ('val', 1, 0, False), ('val', 1, 2, False)]
    flipped = tap_keys(samples, step=2, seq=2, flip_windows=True)
    assert [k for k in flipped if not k[3]] == plain
    assert [k[:3] for k in flipped if k[3]] == [k[:3] for k in plain if k[0] == 'train']
    # with motion each window's frame before its first too: 0 for the first, 1 for the
    # second; the third starts the video, and has none
    before = tap_keys(samples, step=2, seq=2, flip_windows=False, motion=True)
    assert sorted(set(before) - set(plain)) == [('train', 0, 0, False), ('train', 0, 1, False)]


def test_train_targets_drop_hidden_boxes_for_detection_only():
    boxes = np.array([[0.1, 0.2, 0.3, 0.6], [0.5, 0.1, 0.9, 0.4]], np.float32)
    video = VideoTargets('set01', 'video_0001', 640, 360, {0: boxes}, {0: np.array([0, 0])},
                         {0: np.array([1, 0])}, {0: np.array([10.0, 20.0])},
                         {0: ['a', 'b']}, {0: np.array([False, True])})
    every = _targets(video, 0, flip=False)
    visible = _targets(video, 0, flip=True, visible_only=True)
    assert every['boxes'].shape == (2, 4) and every['intent'].tolist() == [1, 0]
    assert visible['labels'].tolist() == [0] and visible['intent'].tolist() == [1]
    assert torch.allclose(visible['boxes'], torch.tensor([[0.7, 0.2, 0.9, 0.6]]))


def test_assignment_order_gives_visible_boxes_the_slots_their_detection_trains():
    assert assignment_order([False, True, False, True]).tolist() == [0, 2, 1, 3]
    # a hidden pedestrian first, in the same cell and shape as a visible one
    boxes = np.array([[0.10, 0.10, 0.16, 0.40], [0.11, 0.12, 0.17, 0.42],
                      [0.60, 0.20, 0.65, 0.45]], np.float32)
    video = VideoTargets('set01', 'video_0001', 640, 360, {0: boxes}, {0: np.zeros(3, int)},
                         {0: np.array([1, 0, 1])}, {0: np.ones(3)}, {0: ['h', 'a', 'b']},
                         {0: np.array([True, False, False])})
    anchors = ((1.0, 1.5), (2.0, 3.0), (3.0, 2.0), (0.5, 1.0), (4.0, 4.0))
    detection = _targets(video, 0, False, visible_only=True)
    intention = _targets(video, 0, False, visible_first=True)
    assert intention['intent'].tolist() == [0, 1, 1]  # 'a', 'b', then the hidden 'h'
    seen = encode_targets(detection['boxes'], (8, 12), anchors, free=True)
    every = encode_targets(intention['boxes'], (8, 12), anchors, free=True)
    for key in ('anchor', 'row', 'col'):
        assert every[key][:2].tolist() == seen[key].tolist()
    # in the annotations' order the hidden one would take the visible one's anchor
    plain = encode_targets(_targets(video, 0, False)['boxes'], (8, 12), anchors, free=True)
    assert plain['anchor'][1] != seen['anchor'][0]


def test_train_anchor_assignment_is_recorded_with_the_weights_kept(tiny_set, tmp_path):
    _, free, _ = _run(tiny_set, tmp_path, 'free', epochs=1, steps_per_epoch=2,
                      anchor_assignment='free')
    assert free['config'].anchor_assignment == 'free'
    assert free['extra']['train_config']['anchor_assignment'] == 'free'
    _, best, _ = _run(tiny_set, tmp_path, 'best', epochs=1, steps_per_epoch=2)
    assert best['config'].anchor_assignment == 'best'  # the init checkpoint's
    # the same start and batches, other targets
    assert free['extra']['history'] != best['extra']['history']


def test_learning_rate_cosine_decays_to_zero():
    cosine = TrainConfig(mode='detector', epochs=4, lr=0.01, schedule='cosine')
    assert learning_rate(cosine, 0) == pytest.approx(0.01)
    assert learning_rate(cosine, 2) == pytest.approx(0.005)
    assert learning_rate(cosine, 4) == pytest.approx(0.0, abs=1e-12)
    assert learning_rate(cosine, 1) > learning_rate(cosine, 3)
    assert learning_rate(TrainConfig(mode='detector', lr=0.01), 3.5) == 0.01


def test_train_auxiliary_needs_init(tiny_set, tmp_path):
    root, _, _ = tiny_set
    with pytest.raises(ValueError, match='pass --init'):
        train(root, tmp_path / 'x', TrainConfig(mode='auxiliary'))
    assert not (tmp_path / 'x').exists()


def test_train_config_validates():
    with pytest.raises(ValueError, match='mode must be one of'):
        TrainConfig(mode='sequential')
    with pytest.raises(ValueError, match='schedule must be one of'):
        TrainConfig(mode='detector', schedule='step')
    with pytest.raises(ValueError, match='window_stride must be >= 0'):
        TrainConfig(mode='auxiliary', window_stride=-1)
    with pytest.raises(ValueError, match='weight_decay must be >= 0'):
        TrainConfig(mode='detector', weight_decay=-1e-4)
    with pytest.raises(ValueError, match='fps must divide'):
        TrainConfig(mode='detector', fps=7.0)
    with pytest.raises(ValueError, match='iou_weight must be >= 0'):
        TrainConfig(mode='detector', iou_weight=-1.0)
    with pytest.raises(ValueError, match='anchor_assignment must be one of'):
        TrainConfig(mode='detector', anchor_assignment='nearest')
    with pytest.raises(ValueError, match='fresh_head and keep_head contradict'):
        TrainConfig(mode='auxiliary', fresh_head=True, keep_head=True)
    for decay in (-0.1, 1.0):
        with pytest.raises(ValueError, match='ema must lie in'):
            TrainConfig(mode='detector', ema=decay)
    for mode in ('auxiliary', 'multitask'):
        with pytest.raises(ValueError, match='freeze_trunk is a detector-mode option'):
            TrainConfig(mode=mode, freeze_trunk=True)
