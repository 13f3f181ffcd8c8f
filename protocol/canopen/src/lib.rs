//! CANopen (CiA 301 subset, CiA 406 encoder, CiA 402 drive, accelerometer PDO) codecs on embedded_can::Frame.
