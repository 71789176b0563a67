# controller=kf: fields, defaults and ranges in the schema of aotorch/controllers/ (kf_schema)
defaults:
  - kf_schema
  - _self_
