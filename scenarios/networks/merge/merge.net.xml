<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-22T04:32:04.178297+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="merge.nod.xml"/>
        <edge-files value="merge.edg.xml"/>
        <connection-files value="merge.con.xml"/>
    </input>

    <output>
        <output-file value="merge.net.xml"/>
    </output>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

    <report>
        <no-warnings value="true"/>
    </report>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,600.00,0.00" origBoundary="0.00,0.00,600.00,0.00" projParameter="!"/>

    <edge id=":drop_0" function="internal">
        <lane id=":drop_0_0" index="0" speed="20.00" length="8.81" shape="296.00,-4.80 298.46,-4.30 300.00,-3.20 301.54,-2.10 304.00,-1.60"/>
    </edge>

    <edge id="in" from="start" to="drop" priority="-1">
        <lane id="in_0" index="0" speed="20.00" length="296.00" shape="0.00,-4.80 296.00,-4.80"/>
        <lane id="in_1" index="1" speed="20.00" length="296.00" shape="0.00,-1.60 296.00,-1.60"/>
    </edge>
    <edge id="out" from="drop" to="end" priority="-1">
        <lane id="out_0" index="0" speed="20.00" length="296.00" shape="304.00,-1.60 600.00,-1.60"/>
    </edge>

    <junction id="drop" type="priority" x="300.00" y="0.00" incLanes="in_0 in_1" intLanes=":drop_0_0" shape="304.00,0.00 304.00,-3.20 300.97,-4.03 299.03,-5.57 297.79,-6.16 296.00,-6.40 296.00,0.00">
        <request index="0" response="0" foes="0" cont="0"/>
    </junction>
    <junction id="end" type="dead_end" x="600.00" y="0.00" incLanes="out_0" intLanes="" shape="600.00,-3.20 600.00,0.00"/>
    <junction id="start" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-6.40"/>

    <connection from="in" to="out" fromLane="0" toLane="0" via=":drop_0_0" dir="s" state="M"/>

    <connection from=":drop_0" to="out" fromLane="0" toLane="0" dir="s" state="M"/>

</net>
