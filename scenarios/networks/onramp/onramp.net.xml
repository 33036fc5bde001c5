<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-22T08:51:52.030269+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="scenarios/networks/onramp/onramp.nod.xml"/>
        <edge-files value="scenarios/networks/onramp/onramp.edg.xml"/>
        <connection-files value="scenarios/networks/onramp/onramp.con.xml"/>
    </input>

    <output>
        <output-file value="scenarios/networks/onramp/onramp.net.xml"/>
    </output>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,40.00" convBoundary="0.00,0.00,1600.00,40.00" origBoundary="0.00,-40.00,1600.00,0.00" projParameter="!"/>

    <edge id=":acc_end_0" function="internal">
        <lane id=":acc_end_0_0" index="0" speed="30.00" length="8.00" shape="996.00,35.20 1004.00,35.20"/>
        <lane id=":acc_end_0_1" index="1" speed="30.00" length="8.00" shape="996.00,38.40 1004.00,38.40"/>
    </edge>
    <edge id=":merge_0" function="internal">
        <lane id=":merge_0_0" index="0" speed="25.00" length="3.21" shape="750.51,31.79 751.46,31.91 752.11,31.97 752.76,32.00 753.71,32.00"/>
    </edge>
    <edge id=":merge_1" function="internal">
        <lane id=":merge_1_0" index="0" speed="30.00" length="3.21" shape="750.50,35.20 753.71,35.20"/>
        <lane id=":merge_1_1" index="1" speed="30.00" length="3.21" shape="750.50,38.40 753.71,38.40"/>
    </edge>

    <edge id="acc" from="merge" to="acc_end" priority="-1">
        <lane id="acc_0" index="0" speed="30.00" length="242.29" acceleration="1" shape="753.71,32.00 996.00,32.00"/>
        <lane id="acc_1" index="1" speed="30.00" length="242.29" shape="753.71,35.20 996.00,35.20"/>
        <lane id="acc_2" index="2" speed="30.00" length="242.29" shape="753.71,38.40 996.00,38.40"/>
    </edge>
    <edge id="down" from="acc_end" to="east" priority="-1">
        <lane id="down_0" index="0" speed="30.00" length="596.00" shape="1004.00,35.20 1600.00,35.20"/>
        <lane id="down_1" index="1" speed="30.00" length="596.00" shape="1004.00,38.40 1600.00,38.40"/>
    </edge>
    <edge id="ramp" from="ramp_start" to="merge" priority="-1">
        <lane id="ramp_0" index="0" speed="20.00" length="252.52" shape="500.21,-1.59 750.51,31.79"/>
    </edge>
    <edge id="up" from="west" to="merge" priority="-1">
        <lane id="up_0" index="0" speed="30.00" length="750.50" shape="0.00,35.20 750.50,35.20"/>
        <lane id="up_1" index="1" speed="30.00" length="750.50" shape="0.00,38.40 750.50,38.40"/>
    </edge>

    <junction id="acc_end" type="priority" x="1000.00" y="40.00" incLanes="acc_0 acc_1 acc_2" intLanes=":acc_end_0_0 :acc_end_0_1" shape="1004.00,40.00 1004.00,33.60 1000.97,32.77 999.03,31.23 997.79,30.64 996.00,30.40 996.00,40.00">
        <request index="0" response="00" foes="00" cont="0"/>
        <request index="1" response="00" foes="00" cont="0"/>
    </junction>
    <junction id="east" type="dead_end" x="1600.00" y="40.00" incLanes="down_0 down_1" intLanes="" shape="1600.00,33.60 1600.00,40.00"/>
    <junction id="merge" type="priority" x="800.00" y="40.00" incLanes="ramp_0 up_0 up_1" intLanes=":merge_0_0 :merge_1_0 :merge_1_1" shape="753.71,40.00 753.71,30.40 752.60,30.39 752.21,30.38 751.83,30.34 751.36,30.29 750.73,30.20 750.30,33.37 750.50,33.60 750.50,40.00">
        <request index="0" response="000" foes="000" cont="0"/>
        <request index="1" response="000" foes="000" cont="0"/>
        <request index="2" response="000" foes="000" cont="0"/>
    </junction>
    <junction id="ramp_start" type="dead_end" x="500.00" y="0.00" incLanes="" intLanes="" shape="500.00,-0.00 500.42,-3.17"/>
    <junction id="west" type="dead_end" x="0.00" y="40.00" incLanes="" intLanes="" shape="0.00,40.00 0.00,33.60"/>

    <connection from="acc" to="down" fromLane="1" toLane="0" via=":acc_end_0_0" dir="s" state="M"/>
    <connection from="acc" to="down" fromLane="2" toLane="1" via=":acc_end_0_1" dir="s" state="M"/>
    <connection from="ramp" to="acc" fromLane="0" toLane="0" via=":merge_0_0" dir="s" state="M"/>
    <connection from="up" to="acc" fromLane="0" toLane="1" via=":merge_1_0" dir="s" state="M"/>
    <connection from="up" to="acc" fromLane="1" toLane="2" via=":merge_1_1" dir="s" state="M"/>

    <connection from=":acc_end_0" to="down" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":acc_end_0" to="down" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":merge_0" to="acc" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":merge_1" to="acc" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":merge_1" to="acc" fromLane="1" toLane="2" dir="s" state="M"/>

</net>
