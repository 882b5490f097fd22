"""Networks: the Darknet/YOLOv2 primary network, the ConvLSTM auxiliary head, their losses."""
