"""Runs a model file written by `python -m imseg_jax.export`, without flax or the training code.

This module imports only the standard library and NumPy; a runtime is imported when a model is
loaded: jax for `.stablehlo` files, onnxruntime or OpenVINO for `.onnx` files. It imports no other
module of the package, so it can be copied next to a model file and used on its own:

  model = exported.load('model.onnx', runtime='openvino')
  out = model(image, motion)      # out['prototypes'], out['motion']['boxes'], ...

Both formats hold the same function of the same inputs and the same metadata (docs/export.md):
- inputs `image` [B, H, W, 3] float32, RGB normalised with YOLACT's statistics
  (`metadata['preprocessing']`), and for two-stream models `motion` [B, H, W, c] float32 (the flow
  in input pixels divided by `flow_scale`, or the normalised paired frame);
- outputs `prototypes` [B, Hp, Wp, K] and, per head, `boxes` [B, D, 4] (normalised corner form),
  `scores` [B, D], `classes` [B, D] int32, `coeffs` [B, D, K], `valid` [B, D] bool and `masks`
  [B, D, H, W] bool at the input resolution, D = the config's `eval.max_detections`;
- metadata: the config the model came from, the input and output signature, the exporter.

A `.stablehlo` file is a zip archive of `metadata.json` and `model.jaxexport` (the bytes of
`jax.export.Exported.serialize()`, with the weights inside); an `.onnx` file carries the same JSON
in its `metadata_props` under the key `imseg_jax`.
"""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np

FORMAT_VERSION = 1
METADATA_KEY = 'imseg_jax'
STABLEHLO_METADATA = 'metadata.json'
STABLEHLO_MODEL = 'model.jaxexport'
FORMATS = {'.stablehlo': 'stablehlo', '.onnx': 'onnx'}
# The runtimes of each format, the first the default.
RUNTIMES = {'stablehlo': ('xla',), 'onnx': ('onnxruntime', 'openvino')}
RUNTIME_NAMES = ('xla', 'onnxruntime', 'openvino')


def file_format(path: str) -> str:
  """'stablehlo' or 'onnx' from the file's extension; ValueError for any other."""
  ext = os.path.splitext(path)[1].lower()
  if ext not in FORMATS:
    raise ValueError(f'{path}: an exported model ends in {" or ".join(FORMATS)}, got {ext!r}')
  return FORMATS[ext]


def read_stablehlo(path: str) -> tuple[dict, bytes]:
  """(metadata, serialised `jax.export.Exported`) of a `.stablehlo` file."""
  try:
    with zipfile.ZipFile(path) as archive:
      metadata = json.loads(archive.read(STABLEHLO_METADATA))
      blob = archive.read(STABLEHLO_MODEL)
  except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
    raise ValueError(f'{path}: not a model file of imseg_jax.export ({e})') from e
  return _checked(metadata, path), blob


def write_stablehlo(path: str, metadata: dict, blob: bytes) -> None:
  """Writes a `.stablehlo` file (the exporter's half of `read_stablehlo`)."""
  with zipfile.ZipFile(path, 'w', zipfile.ZIP_STORED) as archive:
    archive.writestr(STABLEHLO_METADATA, json.dumps(metadata, indent=1, sort_keys=True))
    archive.writestr(STABLEHLO_MODEL, bytes(blob))


def _checked(metadata: dict, path: str) -> dict:
  version = metadata.get('format_version') if isinstance(metadata, dict) else None
  if version != FORMAT_VERSION:
    raise ValueError(f'{path}: export format version {version}, this loader reads '
                     f'{FORMAT_VERSION} (export the model again)')
  return metadata


def unflatten(flat: dict) -> dict:
  """{'motion/boxes': a, 'prototypes': b} -> {'motion': {'boxes': a}, 'prototypes': b}."""
  out = {}
  for name, value in flat.items():
    *parents, leaf = name.split('/')
    node = out
    for parent in parents:
      node = node.setdefault(parent, {})
    node[leaf] = value
  return out


class ExportedModel:
  """An exported model under one runtime: `model(image, motion=None) -> nested dict of arrays`.

  `runtime`: 'xla' (jax) for `.stablehlo`; 'onnxruntime' (default) or 'openvino' for `.onnx`.
  `metadata` is the file's metadata (config, signature); inputs must have the exported shapes.
  """

  def __init__(self, path: str, runtime: str | None = None):
    self.path = path
    self.format = file_format(path)
    self.runtime = runtime or RUNTIMES[self.format][0]
    if self.runtime not in RUNTIMES[self.format]:
      raise ValueError(f'{path}: a {self.format} model runs under '
                       f'{" or ".join(RUNTIMES[self.format])}, not {self.runtime!r}')
    if not os.path.isfile(path):
      raise FileNotFoundError(f'{path}: no such model file')
    self.metadata, self._run = getattr(self, '_load_' + self.runtime)(path)
    self.inputs = self.metadata['inputs']
    self.output_names = [o['name'] for o in self.metadata['outputs']]

  def __call__(self, image, motion=None) -> dict:
    arrays = [image, motion][:len(self.inputs)]
    feed = []
    for spec, array in zip(self.inputs, arrays):
      if array is None:
        raise ValueError(f'{self.path}: input {spec["name"]} {spec["shape"]} is missing')
      array = np.asarray(array, spec['dtype'])
      if list(array.shape) != spec['shape']:
        raise ValueError(f'{self.path}: input {spec["name"]} must be {spec["shape"]} '
                         f'{spec["dtype"]}, got {list(array.shape)}')
      feed.append(np.ascontiguousarray(array))
    if len(self.inputs) == 1 and motion is not None:
      raise ValueError(f'{self.path}: this RGB-only model takes no motion input')
    return unflatten(dict(zip(self.output_names, self._run(feed))))

  def _load_xla(self, path):
    import jax  # pylint: disable=import-outside-toplevel
    metadata, blob = read_stablehlo(path)
    exported = jax.export.deserialize(bytearray(blob))
    platform = jax.default_backend()
    if platform not in exported.platforms:
      raise ValueError(f'{path}: exported for {", ".join(exported.platforms)}; jax runs on '
                       f'{platform} here (export with --platforms {platform})')
    call = jax.jit(exported.call)

    def run(feed):
      return [np.asarray(x) for x in jax.device_get(jax.tree.leaves(call(*feed)))]
    return metadata, run

  def _load_onnxruntime(self, path):
    import onnxruntime  # pylint: disable=import-outside-toplevel
    session = onnxruntime.InferenceSession(path, providers=['CPUExecutionProvider'])
    metadata = _onnx_metadata(session.get_modelmeta().custom_metadata_map, path)
    names = [o['name'] for o in metadata['outputs']]
    inputs = [i.name for i in session.get_inputs()]

    def run(feed):
      return session.run(names, dict(zip(inputs, feed)))
    return metadata, run

  def _load_openvino(self, path):
    import openvino  # pylint: disable=import-outside-toplevel
    core = openvino.Core()
    network = core.read_model(path)
    metadata = _onnx_metadata(_openvino_metadata(network), path)
    # f32 throughout: on CPUs with bf16 or AMX units OpenVINO otherwise computes in bf16.
    compiled = core.compile_model(network, 'CPU', {'INFERENCE_PRECISION_HINT': 'f32'})
    request = compiled.create_infer_request()
    outputs = [compiled.output(o['name']) for o in metadata['outputs']]

    def run(feed):
      result = request.infer(feed)
      return [np.asarray(result[o]) for o in outputs]
    return metadata, run


def _onnx_metadata(props: dict, path: str) -> dict:
  if METADATA_KEY not in props:
    raise ValueError(f'{path}: no {METADATA_KEY} metadata (not a model of imseg_jax.export)')
  return _checked(json.loads(props[METADATA_KEY]), path)


def _openvino_metadata(network) -> dict:
  """Our entry of the ONNX metadata_props, which OpenVINO's ONNX frontend keeps in rt_info."""
  where = ['framework', METADATA_KEY]
  return {METADATA_KEY: network.get_rt_info(where).astype(str)} if network.has_rt_info(
      where) else {}


def load(path: str, runtime: str | None = None) -> ExportedModel:
  """The exported model at `path` under `runtime` (default: xla for .stablehlo, onnxruntime for
  .onnx)."""
  return ExportedModel(path, runtime)
