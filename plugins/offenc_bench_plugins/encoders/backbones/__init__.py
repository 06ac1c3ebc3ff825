"""The networks the built-in encoder plugins are made of (no plugin here): the 3D-ResNet18 backbone
(``resnet3d``), DPC's ConvGRU (``convgru``), the YOLOPv2-style neck and task heads (``multitask_heads``),
CenterNet-style boxes (``centernet``) and the TorchScript loader of your own encoder (``own_encoder``)."""
