"""Drive-log readers behind one interface (see records.DriveLog); ``open_log`` picks one by path."""
