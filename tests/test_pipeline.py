"""Input pipeline: fixed-shape batches, determinism, resumption, eval padding, TFDS round trip."""

import json
import sys

import cv2
import jax
import numpy as np
import pytest

from imseg_jax import config as config_lib
from imseg_jax import masks as mask_lib
from imseg_jax.data import datasets
from imseg_jax.data import files
from imseg_jax.data import flow as flow_lib
from imseg_jax.data import format as fmt
from imseg_jax.data import inputs
from imseg_jax.data import pipeline
from imseg_jax.data import tfds_builder
from imseg_jax.errors import DataError

H, W = 48, 64
OUT_H, OUT_W = 32, 40
NUM_FRAMES = 7
NEGATIVE = (1, 4)        # frames with no objects; the others have 1 + i % 3
FLOW = (3.0, -1.5)       # constant flow of every frame, px at 64x48


def write_root(root, flow=True):
  """A canonical root: NUM_FRAMES textured 48x64 frames, rectangles as RLE, constant .flo flow."""
  rng = np.random.default_rng(0)
  categories = [{'id': 1, 'name': 'car'}, {'id': 7, 'name': 'pedestrian'}]
  images, annotations = [], []
  for i in range(NUM_FRAMES):
    frame = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    files.write_image(root / 'images' / f'{i:03d}.png', frame)
    files.write_image(root / 'pairs' / f'{i:03d}.png', np.roll(frame, (1, 2), (0, 1)))
    image = {'id': 100 + i, 'file_name': f'{i:03d}.png', 'pair_file_name': f'{i:03d}.png',
             'width': W, 'height': H, 'sequence': 's', 'frame_index': i}
    if flow:
      flow_lib.write_flow(root / 'flow' / f'{i:03d}.flo',
                         np.broadcast_to(np.float32(FLOW), (H, W, 2)))
      image['flow_file_name'] = f'{i:03d}.flo'
    images.append(image)
    for k in range(0 if i in NEGATIVE else 1 + i % 3):
      x, y, w, h = 4 + 18 * k, 6 + 3 * i, 14, 12 + k
      mask = np.zeros((H, W), np.uint8)
      mask[y:y + h, x:x + w] = 1
      annotations.append({
          'id': len(annotations) + 1, 'image_id': 100 + i, 'category_id': (1, 7)[k % 2],
          'bbox': [x, y, w, h], 'area': w * h, 'iscrowd': int(k == 2),
          'segmentation': fmt.mask_to_rle(mask), 'moving': (i + k) % 2})
  fmt.write_split(root, 'train', images, annotations, categories)
  return root


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  return write_root(tmp_path_factory.mktemp('canonical'))


@pytest.fixture(scope='module')
def tfds_dir(root, tmp_path_factory):
  return tfds_builder.build_tfds(root, tmp_path_factory.mktemp('tfds')).data_dir


def data_cfg(**overrides):
  cfg = config_lib.base_config().data
  cfg.update(dict(height=OUT_H, width=OUT_W, max_instances=2))
  cfg.update(overrides)
  return cfg


def batches(loader, n):
  it = iter(loader)
  return [next(it) for _ in range(n)]


def assert_batches_equal(a, b):
  assert a.keys() == b.keys()
  for key in a:
    np.testing.assert_array_equal(a[key], b[key], err_msg=key)


SPEC = {'image': ((OUT_H, OUT_W, 3), np.float32), 'boxes': ((2, 4), np.float32),
        'classes': ((2,), np.int32), 'moving': ((2,), np.int32), 'crowd': ((2,), np.bool_),
        'masks': ((2, OUT_H, OUT_W), np.uint8), 'valid': ((2,), np.bool_),
        'image_id': ((), np.int32)}


@pytest.mark.parametrize('motion_mode, channels', [('rgb', None), ('rgb_rgb', 3), ('rgb_of', 2)])
def test_batches_have_fixed_shapes_and_dtypes(root, motion_mode, channels):
  spec = dict(SPEC)
  if channels:
    spec['motion'] = ((OUT_H, OUT_W, channels), np.float32)
  loader = pipeline.make_loader(root, 'train', data_cfg(), motion_mode, 3, train=True, seed=0,
                                shard_index=0, shard_count=1)
  for batch in batches(loader, 3):
    assert set(batch) == set(spec)
    for key, (shape, dtype) in spec.items():
      assert batch[key].shape == (3, *shape) and batch[key].dtype == dtype, key
    assert ((batch['boxes'] >= 0) & (batch['boxes'] <= 1)).all()
    assert not batch['masks'][~batch['valid']].any() and not batch['classes'][~batch['valid']].any()


def test_train_order_and_augmentation_are_deterministic_per_seed(root):
  make = lambda seed: pipeline.make_loader(root, 'train', data_cfg(), 'rgb_of', 2, train=True,
                                           seed=seed, shard_index=0, shard_count=1)
  first, again, other = batches(make(3), 4), batches(make(3), 4), batches(make(4), 4)
  for a, b in zip(first, again):
    assert_batches_equal(a, b)
  assert any(not np.array_equal(a['image'], b['image']) for a, b in zip(first, other))


def test_epochs_cover_the_split_in_new_orders(root):
  loader = pipeline.make_loader(root, 'train', data_cfg(), 'rgb', 1, train=True, seed=0,
                                shard_index=0, shard_count=1, num_epochs=2)
  ids = [int(b['image_id'][0]) for b in loader]
  assert len(ids) == 2 * NUM_FRAMES
  assert sorted(ids[:NUM_FRAMES]) == sorted(ids[NUM_FRAMES:]) == list(range(100, 100 + NUM_FRAMES))
  assert ids[:NUM_FRAMES] != ids[NUM_FRAMES:]


def test_state_resumes_to_the_identical_next_batch(root):
  make = lambda: pipeline.make_loader(root, 'train', data_cfg(), 'rgb_rgb', 2, train=True,
                                      seed=1, shard_index=0, shard_count=1)
  it = iter(make())
  for _ in range(5):                      # past the first epoch
    next(it)
  state = json.dumps(it.get_state())
  expected = next(it)
  resumed = iter(make())
  resumed.set_state(json.loads(state))
  assert_batches_equal(next(resumed), expected)


def test_eval_keeps_order_pads_the_last_batch_and_does_not_augment(root):
  cfg = data_cfg(max_instances=4)
  out = list(pipeline.make_loader(root, 'train', cfg, 'rgb_of', 3, train=False, seed=0,
                                  shard_index=0, shard_count=1))
  assert len(out) == 3
  ids = np.concatenate([b['image_id'] for b in out])
  np.testing.assert_array_equal(ids, [*range(100, 100 + NUM_FRAMES), -1, -1])
  last = out[-1]
  assert not last['valid'][1:].any() and not last['masks'][1:].any()
  valid = np.concatenate([b['valid'] for b in out])
  for i in NEGATIVE:
    assert not valid[i].any()
  np.testing.assert_array_equal(valid.sum(1)[:NUM_FRAMES], [1, 0, 3, 1, 0, 3, 1])
  raw = pipeline.FrameSource(root, 'train', cfg.categories, need_flow=True)[2]
  expected = inputs.normalize_image(
      cv2.resize(raw['image'], (OUT_W, OUT_H), interpolation=cv2.INTER_LINEAR))
  np.testing.assert_allclose(out[0]['image'][2], expected, atol=1e-6)
  np.testing.assert_allclose(out[0]['boxes'][2, :3], raw['boxes'] / [W, H, W, H], atol=1e-6)
  np.testing.assert_array_equal(out[0]['classes'][2, :3], [1, 4, 1])   # car, pedestrian by name
  np.testing.assert_array_equal(out[0]['crowd'][2, :3], [False, False, True])
  flow_px = out[0]['motion'][2] * cfg.flow_scale
  np.testing.assert_allclose(flow_px, np.broadcast_to(
      np.float32([FLOW[0] * OUT_W / W, FLOW[1] * OUT_H / H]), flow_px.shape), rtol=1e-5)


def test_shards_split_the_data_evenly(root):
  ids, lengths = [], []
  for shard in range(2):
    for train in (False, True):
      loader = pipeline.make_loader(root, 'train', data_cfg(), 'rgb', 2, train=train,
                                    seed=0, shard_index=shard, shard_count=2, num_epochs=1)
      got = np.concatenate([b['image_id'] for b in loader])
      ids.append(got)
      lengths.append(len(got))
  assert lengths == [4, 4, 4, 4]          # eval pads 7 to 2 x 4; train wraps one frame
  all_ids = list(range(100, 100 + NUM_FRAMES))
  assert sorted(i for i in np.concatenate(ids[0::2]) if i >= 0) == all_ids
  assert set(np.concatenate(ids[1::2])) == set(all_ids)


def test_tfds_round_trip_matches_the_canonical_source(root, tfds_dir):
  assert 'tensorflow' not in sys.modules
  categories = config_lib.CATEGORIES
  canonical = pipeline.FrameSource(root, 'train', categories, need_flow=True)
  stored = pipeline.TfdsFrameSource(tfds_dir, 'train', categories, need_flow=True)
  assert len(stored) == len(canonical) == NUM_FRAMES
  for i in range(NUM_FRAMES):
    a, b = canonical[i], stored[i]
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)
      assert np.asarray(a[key]).dtype == np.asarray(b[key]).dtype, key
  from_root = pipeline.make_loader(root, 'train', data_cfg(), 'rgb_of', 2, train=True, seed=2,
                                   shard_index=0, shard_count=1)
  from_tfds = pipeline.make_loader(tfds_dir, 'train', data_cfg(), 'rgb_of', 2, train=True,
                                   seed=2, shard_index=0, shard_count=1)
  for a, b in zip(batches(from_root, 2), batches(from_tfds, 2)):
    assert_batches_equal(a, b)


def test_tfds_split_matches_the_canonical_split(root, tfds_dir):
  canonical, stored = datasets.load_split(root, 'train'), datasets.load_split(tfds_dir, 'train')
  assert isinstance(canonical, fmt.Split) and isinstance(stored, fmt.Split)
  assert stored.categories == canonical.categories
  image_keys = ('id', 'file_name', 'width', 'height')
  assert [{k: im[k] for k in image_keys} for im in stored.images] == [
      {k: im[k] for k in image_keys} for im in canonical.images]
  ann_keys = ('id', 'image_id', 'category_id', 'bbox', 'iscrowd', 'moving', 'segmentation')
  assert stored.anns_by_image == {i: [{k: a[k] for k in ann_keys} for a in anns]
                                  for i, anns in canonical.anns_by_image.items()}
  with pytest.raises(DataError, match="no split 'val'"):
    datasets.load_split(tfds_dir, 'val')


def test_computed_flow_and_missing_flow_files(tmp_path):
  root = write_root(tmp_path)
  (root / 'flow' / '003.flo').unlink()
  message = r'003\.png.*flow/003\.flo.*python -m imseg_jax\.data\.precompute_flow'
  with pytest.raises(DataError, match=message):
    pipeline.make_loader(root, 'train', data_cfg(), 'rgb_of', 2, train=True, seed=0)
  source = pipeline.FrameSource(root, 'train', config_lib.CATEGORIES, need_flow=True,
                                flow_source='dis-ultrafast')
  assert source[0]['flow'].shape == (H, W, 2) and source[0]['flow'].dtype == np.float32
  with pytest.warns(UserWarning, match=r'train\.json.*pedestrian'):
    source = pipeline.FrameSource(root, 'train', ('car', 'van'), need_flow=False)
  labels = np.concatenate([source[i]['classes'] for i in range(len(source))])
  assert set(labels.tolist()) == {0, 1}    # pedestrians: no semantic label (ignored by that head)


def test_sources_read_only_what_the_motion_mode_needs(tmp_path, tfds_dir):
  categories = config_lib.CATEGORIES
  for dataset in (write_root(tmp_path), tfds_dir):
    for need_flow, need_pair in ((True, False), (False, False), (False, True), (True, True)):
      raw = pipeline.open_source(dataset, 'train', categories, need_flow, 'file',
                                 need_pair=need_pair)[0]
      assert {'pair', 'flow'} & set(raw) == {k for k, on in (('pair', need_pair),
                                                          ('flow', need_flow)) if on}
    computed = pipeline.open_source(dataset, 'train', categories, True, 'dis-ultrafast',
                                    need_pair=False)[0]
    assert 'pair' not in computed and computed['flow'].shape == (H, W, 2)
  # Training RGB+OF and RGB never open a pair file.
  for path in (tmp_path / 'pairs').iterdir():
    path.unlink()
  for mode in ('rgb_of', 'rgb'):
    batch = batches(pipeline.make_loader(tmp_path, 'train', data_cfg(), mode, 2, train=True,
                                         seed=0, shard_index=0, shard_count=1), 1)[0]
    assert batch['image'].shape == (2, OUT_H, OUT_W, 3)


def test_normalize_round_trip():
  rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)
  x = inputs.normalize_image(rgb)
  assert x.dtype == np.float32 and abs(float(x.mean())) < 1.0
  np.testing.assert_array_equal(inputs.denormalize_image(x), rgb)


def test_batches_and_states_do_not_depend_on_the_number_of_workers(root):
  make = lambda workers: pipeline.make_loader(root, 'train', data_cfg(num_workers=workers),
                                              'rgb_of', 2, train=True, seed=0, shard_index=0,
                                              shard_count=1)
  reference = batches(make(0), 6)
  it = iter(make(2))
  try:
    for a, b in zip(reference, [next(it) for _ in range(3)]):
      assert_batches_equal(a, b)
    state = json.loads(json.dumps(it.get_state()))
  finally:
    it.close()
  assert state == {'next_index': 3}
  for workers in (0, 1):                  # a state restores into any number of workers
    resumed = iter(make(workers))
    try:
      resumed.set_state(state)
      for expected in reference[3:5]:
        assert_batches_equal(next(resumed), expected)
    finally:
      resumed.close()


def test_num_workers_auto_and_bad_values(monkeypatch):
  assert pipeline.num_workers(data_cfg()) == 0             # auto, CPU-only run: in-process
  monkeypatch.setattr(pipeline.jax, 'default_backend', lambda: 'gpu')
  for cores, workers in ((16, 8), (6, 3), (64, 8)):
    monkeypatch.setattr(pipeline.os, 'cpu_count', lambda cores=cores: cores)
    assert pipeline.num_workers(data_cfg()) == workers
  assert pipeline.num_workers(data_cfg(num_workers=3)) == 3
  with pytest.raises(ValueError, match='data.num_workers'):
    pipeline.num_workers(data_cfg(num_workers=-2))


def test_training_batches_get_camouflaged_movers_and_evaluation_batches_do_not(root):
  """`data.augment.paste_prob` reaches the loader: training samples of RGB+OF gain moving
  class-0 instances (data/paste.py), evaluation samples stay as they were."""
  def first(paste_prob, train):
    cfg = data_cfg(max_instances=6)
    cfg.augment.paste_prob = paste_prob
    loader = pipeline.make_loader(root, 'train', cfg, 'rgb_of', NUM_FRAMES, train=train, seed=0,
                                  shard_index=0, shard_count=1)
    return batches(loader, 1)[0]
  plain, pasted = first(0.0, True), first(1.0, True)
  extra = pasted['valid'] & ~plain['valid']
  gained = pasted['valid'].sum(1) - plain['valid'].sum(1)
  assert (gained >= 0).all() and (gained > 0).sum() >= NUM_FRAMES - 2   # unless a crop fills it
  assert (pasted['moving'][extra] == 1).all() and (pasted['classes'][extra] == 0).all()
  np.testing.assert_array_equal(pasted['classes'][plain['valid']], plain['classes'][plain['valid']])
  assert_batches_equal(first(1.0, False), first(0.0, False))


def test_masks_at_the_losses_sizes(root):
  sizes = {'masks': (8, 10), 'segm_masks': (4, 5)}
  make = lambda **kw: pipeline.make_loader(root, 'train', data_cfg(), 'rgb_of', 3, train=True,
                                           seed=5, shard_index=0, shard_count=1, **kw)
  full, small = batches(make(), 3), batches(make(mask_sizes=sizes), 3)
  resize = {key: jax.jit(lambda m, size=size: mask_lib.image_masks(m > 0, size))
            for key, size in sizes.items()}
  for a, b in zip(full, small):
    assert set(b) == set(a) | {'segm_masks'}
    for key, size in sizes.items():
      assert b[key].shape == (3, 2, *size) and b[key].dtype == np.uint8
      expected = resize[key](a['masks'].reshape(6, OUT_H, OUT_W)).reshape(3, 2, *size)
      np.testing.assert_array_equal(b[key], expected)     # the losses' own downsampling
    assert b['masks'][b['valid']].any()
    assert_batches_equal({k: v for k, v in a.items() if k != 'masks'},
                         {k: v for k, v in b.items() if 'masks' not in k})


def test_frame_cache_gives_the_same_batches_and_decodes_each_frame_once(root, tfds_dir, tmp_path,
                                                                        monkeypatch):
  """`data.frame_cache`: the batches of a run without it, for a canonical root and a TFDS
  dataset (frame and pair), one .npy per distinct frame, and no decode on the second pass."""
  for dataset, name in ((root, 'canonical'), (tfds_dir, 'tfds')):
    cache = tmp_path / name
    make = lambda **kw: pipeline.make_loader(dataset, 'train', data_cfg(**kw), 'rgb_rgb', 2,
                                             train=True, seed=5, shard_index=0, shard_count=1)
    expected = batches(make(), 4)
    for a, b in zip(expected, batches(make(frame_cache=str(cache)), 4)):
      assert_batches_equal(a, b)
    entries = sorted(cache.glob('*/*.npy'))
    assert len(entries) == 2 * NUM_FRAMES          # each frame and each pair, once
    decoded = []
    monkeypatch.setattr(files, 'imdecode', lambda *a: decoded.append(a) or 1 / 0)
    for a, b in zip(expected, batches(make(frame_cache=str(cache)), 4)):
      assert_batches_equal(a, b)
    assert not decoded
    monkeypatch.undo()


def test_frame_cache_rewrites_a_damaged_entry_and_survives_a_failed_write(tmp_path, monkeypatch):
  monkeypatch.setattr(files.DecodedCache, '_write_failed', False)   # warned once per process
  frame = np.random.default_rng(1).integers(0, 256, (6, 5, 3), dtype=np.uint8)
  files.write_image(tmp_path / 'f.png', frame)
  data = files.read_bytes(tmp_path / 'f.png')
  cache = files.DecodedCache(tmp_path / 'cache')
  np.testing.assert_array_equal(cache.image(data, 'f.png'), frame)
  entry = cache.path(data)
  with open(entry, 'r+b') as f:                     # a damaged entry: decoded and written again
    f.truncate(40)
  np.testing.assert_array_equal(cache.image(data, 'f.png'), frame)
  np.testing.assert_array_equal(np.load(entry), frame)
  blocked = files.DecodedCache(tmp_path / 'f.png')  # a file where the folder should be
  with pytest.warns(UserWarning, match='cannot write'):
    np.testing.assert_array_equal(blocked.image(data, 'f.png'), frame)
  with pytest.raises(DataError, match='bad.png: corrupt'):
    cache.image(b'not an image', 'bad.png')
