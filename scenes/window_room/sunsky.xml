<!-- lightslice-mi window room lit by sun and sky through its windows, standing on a 120 m x 120 m
     ground plane (20x the room). Authored for this project (CC0). Parameters as in ../shared/scenes. -->
<scene version="3.0.0">
    <default name="integrator" value="path"/>
    <default name="max_depth" value="8"/>
    <default name="spp" value="16"/>
    <default name="resx" value="320"/>
    <default name="resy" value="180"/>
    <default name="ground" value="60"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <include filename="room.xml"/>

    <shape type="rectangle"> <!-- ground, half-size $ground m -->
        <transform name="to_world"><scale x="$ground" y="$ground"/><rotate x="1" angle="-90"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.30, 0.28, 0.22"/></bsdf>
    </shape>

    <emitter type="sunsky">
        <vector name="sun_direction" x="0.75" y="0.3" z="0.5"/>
        <float name="turbidity" value="3"/>
        <float name="sun_scale" value="10"/>
        <float name="sky_scale" value="10"/>
        <transform name="to_world"><rotate x="1" angle="-90"/></transform>
    </emitter>
</scene>
