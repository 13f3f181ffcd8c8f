//! slcan (Lawicel) ASCII CAN protocol, adapter and host side.
