"""Writes the torchvision fixtures of tests/test_pretrained.py (needs torch and torchvision).

  python tests/data/make_torchvision_fixtures.py --out tests/data/torchvision
  python tests/data/make_torchvision_fixtures.py --out /tmp/tv_full --full

For each model: `<name>.pth`, a torchvision backbone's state dict saved with torch.save (random
weights, with BatchNorm statistics and affine parameters drawn away from their defaults so that
they matter), and `<name>.npz` with an input image (NHWC) and torchvision's C3, C4, C5 for it in
eval mode (NHWC). MobileNetV2 and ShuffleNetV2 are saved in PyTorch's legacy (pre-1.6) format,
as torchvision's published files of those two are; the others in the zip format. `fixtures.json`
lists the models: our backbone name, its width multiplier, and the input size.

The committed fixtures are 1/8 widths of ResNet50 (built from torchvision's own Bottleneck),
MobileNetV2, ShuffleNetV2 and EfficientNet-B0 without their classifier layers, stored in float16
(torchvision's features are computed from the same rounded weights). `--full` writes the published
networks (ResNet50/101, MobileNetV2, ShuffleNetV2 x1.0, EfficientNet-B0..B3) whole in float32,
classifiers included (hundreds of MB), for a local check:
IMSEG_JAX_TORCHVISION_FIXTURES=/tmp/tv_full pytest tests/test_pretrained.py.

Also writes tests/data/torchvision_keys.json (every tensor name and shape of the published
networks' state dicts) and, in --out, `reader.pth` (zip format), `reader_legacy.pth` (legacy
format) and `reader.npz`: tensors of several dtypes, a transposed view and an offset slice, under
a 'state_dict' key, and their values.
"""

import argparse
import json
import os

import numpy as np
import torch
import torchvision
from torchvision.models import efficientnet as tv_efficientnet
from torchvision.models import resnet as tv_resnet

LEGACY = ('mobilenet_v2', 'shufflenet_v2')
# The classifier layers each network's feature extractor leaves out.
UNUSED = {'resnet50': ('fc.',), 'mobilenet_v2': ('features.18.', 'classifier.'),
          'shufflenet_v2': ('conv5.', 'fc.'), 'efficientnet_b0': ('features.8.', 'classifier.')}


def features(model, name, x):
  """(C3, C4, C5) of a torchvision classification model, as the backbones here define them."""
  if name.startswith('resnet'):
    x = model.maxpool(model.relu(model.bn1(model.conv1(x))))
    c2 = model.layer1(x)
    c3 = model.layer2(c2)
    c4 = model.layer3(c3)
    return c3, c4, model.layer4(c4)
  if name == 'shufflenet_v2':
    c3 = model.stage2(model.maxpool(model.conv1(x)))
    c4 = model.stage3(c3)
    return c3, c4, model.stage4(c4)
  # MobileNetV2 blocks 6, 13, 17 and EfficientNet stages 3, 5, 7 end at strides 8, 16, 32.
  taps = (6, 13, 17) if name == 'mobilenet_v2' else (3, 5, 7)
  outs = []
  for i, layer in enumerate(model.features[:taps[-1] + 1]):
    x = layer(x)
    if i in taps:
      outs.append(x)
  return tuple(outs)


def eighth_resnet50():
  """torchvision's ResNet50 with every width divided by 8 (our resnet50 at width 0.125)."""
  model = tv_resnet.ResNet(tv_resnet.Bottleneck, [3, 4, 6, 3])
  model.inplanes = 8
  model.conv1 = torch.nn.Conv2d(3, 8, 7, 2, 3, bias=False)
  model.bn1 = torch.nn.BatchNorm2d(8)
  for i, (planes, blocks) in enumerate(zip((8, 16, 32, 64), (3, 4, 6, 3)), start=1):
    setattr(model, f'layer{i}', model._make_layer(tv_resnet.Bottleneck, planes, blocks,
                                                  stride=1 if i == 1 else 2))
  model.fc = torch.nn.Identity()
  return model


def tiny_models():
  """(our name, width multiplier, torchvision model) at an eighth of the width."""
  setting, last = tv_efficientnet._efficientnet_conf('efficientnet_b0', width_mult=0.125,
                                                     depth_mult=1.0)
  return [
      ('resnet50', 0.125, eighth_resnet50()),
      ('mobilenet_v2', 0.125, torchvision.models.MobileNetV2(width_mult=0.125)),
      # Our ShuffleNetV2 rounds 116/232/464 x 0.125 to even 14/28/58 channels.
      ('shufflenet_v2', 0.125, torchvision.models.ShuffleNetV2([4, 8, 4],
                                                               [24, 14, 28, 58, 1024])),
      ('efficientnet_b0', 0.125, tv_efficientnet.EfficientNet(setting, 0.2, last_channel=last)),
  ]


def full_models():
  m = torchvision.models
  return [(name, 1.0, builder()) for name, builder in (
      ('resnet50', m.resnet50), ('resnet101', m.resnet101), ('mobilenet_v2', m.mobilenet_v2),
      ('shufflenet_v2', m.shufflenet_v2_x1_0), ('efficientnet_b0', m.efficientnet_b0),
      ('efficientnet_b1', m.efficientnet_b1), ('efficientnet_b2', m.efficientnet_b2),
      ('efficientnet_b3', m.efficientnet_b3))]


def randomise_batchnorm(model, generator):
  for module in model.modules():
    if isinstance(module, torch.nn.BatchNorm2d):
      n = module.num_features
      module.running_mean.copy_(0.1 * torch.randn(n, generator=generator))
      module.running_var.copy_(0.5 + torch.rand(n, generator=generator))
      module.weight.data.copy_(0.8 + 0.4 * torch.rand(n, generator=generator))
      module.bias.data.copy_(0.1 * torch.randn(n, generator=generator))


def save(obj, path, legacy):
  torch.save(obj, path, _use_new_zipfile_serialization=not legacy)


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument('--out', required=True)
  parser.add_argument('--full', action='store_true')
  args = parser.parse_args()
  os.makedirs(args.out, exist_ok=True)
  generator = torch.Generator().manual_seed(0)
  torch.manual_seed(0)
  size = 96 if args.full else 64
  listing = {}
  for name, width, model in (full_models() if args.full else tiny_models()):
    with torch.no_grad():
      randomise_batchnorm(model, generator)
      model.eval()
      if not args.full:  # float16 files; the features come from the same rounded weights
        model.half().float()
      state = model.state_dict()
      if not args.full:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()
                 if not k.startswith(UNUSED[name])}
      save(state, os.path.join(args.out, f'{name}.pth'), name in LEGACY)
      x = torch.randn(1, 3, size, size, generator=generator)
      outs = features(model, name, x)
    np.savez(os.path.join(args.out, f'{name}.npz'), image=x.permute(0, 2, 3, 1).numpy(),
             **{level: t.permute(0, 2, 3, 1).numpy() for level, t in zip(('C3', 'C4', 'C5'),
                                                                       outs)})
    listing[name] = {'width_multiplier': width, 'size': size}
  base = torch.arange(24, dtype=torch.float32).reshape(2, 3, 4)
  tensors = {'float32': base, 'transposed': base.transpose(0, 2), 'offset': base[1:, 1:],
             'float16': base.half(), 'bfloat16': base.bfloat16(), 'float64': base.double(),
             'int64': torch.tensor(7), 'bool': base > 10, 'uint8': base.to(torch.uint8)}
  for legacy, file in ((False, 'reader.pth'), (True, 'reader_legacy.pth')):
    save({'state_dict': tensors, 'epoch': 3}, os.path.join(args.out, file), legacy)
  np.savez(os.path.join(args.out, 'reader.npz'),
           **{k: v.float().numpy() if k == 'bfloat16' else v.numpy() for k, v in tensors.items()})
  with open(os.path.join(args.out, 'fixtures.json'), 'w') as f:
    json.dump(listing, f, indent=1)
  keys = {name: {k: list(v.shape) for k, v in model.state_dict().items()}
          for name, _, model in full_models()}
  with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'torchvision_keys.json'),
            'w') as f:
    json.dump(keys, f, separators=(',', ':'))


if __name__ == '__main__':
  main()
