//! KVH 1750/1760/1775 serial IMU message codec.
