//! Building blocks with weights, loaded by PyTorch `state_dict` prefix: the K-net, the
//! ResNet-18 BasicBlock encoder and the transposed-conv decoder of SPEC §5.
