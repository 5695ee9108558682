# One sample of a tactile glove (or simulated touch sensors).
# raw: one value per sensor, in the order of the named layout (schemas/layouts/<layout>.json);
#      glove volts for recordings, newtons converted to glove volts for simulated demonstrations.
std_msgs/Header header
float32[] raw
string layout
