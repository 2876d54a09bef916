# The continuous (flow-matching trajectory) twin of tiny_discrete.yaml.
base: tiny_discrete.yaml
name: tiny_continuous
backbone:
  name: continuous
