# controller=lrkf: fields, defaults and ranges in the schema of aotorch/controllers/ (lrkf_schema)
defaults:
  - lrkf_schema
  - _self_
