"""Tests of `python -m imseg_jax.data.precompute_flow`: computing, resuming, recording, bad
roots."""

import numpy as np

from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import precompute_flow
from test_flow import SHIFT
from test_flow import _texture_pair


def _make_root(root, frames=(('train', 3), ('val', 1))):
  image_id = 0
  for split, n in frames:
    images = []
    for i in range(n):
      image_id += 1
      frame, pair = _texture_pair(h=32, w=40, seed=image_id)
      name = f'{split}/seq/{i:03d}.png'
      files.write_image(f'{root}/images/{name}', frame)
      files.write_image(f'{root}/pairs/{name}', pair)
      images.append({'id': image_id, 'file_name': name, 'pair_file_name': name, 'width': 40,
                     'height': 32, 'sequence': 'seq', 'frame_index': i})
    fmt.write_split(root, split, images, [], [{'id': 1, 'name': 'car'}])


def test_flow_cli_computes_resumes_and_records(tmp_path, capsys):
  _make_root(tmp_path)
  # A split that repeats the train frames: their flow is computed once and recorded in both.
  fmt.write_split_json(tmp_path, 'all', fmt.read_split_json(tmp_path, 'train'))
  assert precompute_flow.main([str(tmp_path), '--workers', '2', '--method', 'dis-fast']) == 0
  assert 'computed 4, skipped 0, failed 0' in capsys.readouterr().out
  for split in ('train', 'val', 'all'):
    for image in fmt.read_split(tmp_path, split).images:
      assert image['flow_file_name'] == image['file_name'].replace('.png', '.flo')
      data = fmt.read_frame(tmp_path, image, need_flow=True)
      np.testing.assert_allclose(np.median(data['flow'][8:-8, 8:-8].reshape(-1, 2), 0), SHIFT,
                                 atol=0.5)

  # A damaged flow file is recomputed, the others are kept.
  damaged = tmp_path / 'flow' / 'train' / 'seq' / '001.flo'
  damaged.write_bytes(damaged.read_bytes()[:100])
  assert precompute_flow.main([str(tmp_path), '--workers', '1', '--splits', 'train']) == 0
  assert 'computed 1, skipped 2, failed 0' in capsys.readouterr().out
  assert flow_lib.read_flo(damaged).shape == (32, 40, 2)

  assert precompute_flow.main([str(tmp_path), '--workers', '1', '--splits', 'val',
                               '--format', 'png']) == 0
  assert 'computed 1, skipped 0' in capsys.readouterr().out
  assert fmt.read_split(tmp_path, 'val').images[0]['flow_file_name'] == 'val/seq/000.png'


def test_flow_cli_reports_missing_pairs(tmp_path, capsys):
  _make_root(tmp_path, frames=(('train', 2),))
  (tmp_path / 'pairs' / 'train' / 'seq' / '000.png').unlink()
  assert precompute_flow.main([str(tmp_path), '--workers', '1']) == 2
  captured = capsys.readouterr()
  assert 'computed 1, skipped 0, failed 1' in captured.out
  assert 'pairs/train/seq/000.png' in captured.err
  images = fmt.read_split(tmp_path, 'train').images
  assert 'flow_file_name' not in images[0] and images[1]['flow_file_name'] == 'train/seq/001.flo'


def test_flow_cli_rejects_bad_roots(tmp_path, capsys):
  assert precompute_flow.main([str(tmp_path), '--workers', '1']) == 2
  assert 'no split JSON files' in capsys.readouterr().err
  (tmp_path / 'annotations').mkdir()
  (tmp_path / 'annotations' / 'train.json').write_text('{"images": [{"id": 1}]}')
  assert precompute_flow.main([str(tmp_path), '--workers', '1']) == 2
  assert 'train.json: images entry 1 lacks required keys' in capsys.readouterr().err
