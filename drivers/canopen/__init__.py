"""``drivers.canopen``: heater (CiA 404) and gripper (CiA 401) over CANopen, with simulators."""
