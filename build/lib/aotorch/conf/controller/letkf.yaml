# controller=letkf: fields, defaults and ranges in the schema of aotorch/controllers/ (letkf_schema)
defaults:
  - letkf_schema
  - _self_
