"""Teams: every row of Pirqa belongs to one."""
